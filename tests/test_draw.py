"""`usdfog draw`: the server's API and its safety checks, and the page in a real headless Chromium
(Debian's `chromium`, driven by Playwright): draw one pattern of each kind with the mouse, save,
check the stage with `usdfog pattern list --json`, fit from the page and see the after image.

The server runs as `usdfog draw` does, through `usdfog.draw.serve`, in a subprocess on a free port
of 127.0.0.1, over a copy of the street-lamps example with a 120x80 scene image."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import psutil
import pytest

from usdfog.cli import main as cli

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "street_lamps"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
def example(directory: Path) -> tuple[Path, Path]:
    """The street-lamps stage copied to `directory`, with a fit set-up layer (no patterns) whose
    scene image is 120x80."""
    directory.mkdir()
    for name in ("street_lamps.usda", "look.usda", "target.jpg"):
        shutil.copy(EXAMPLE / name, directory / name)
    stage, layer = directory / "street_lamps.usda", directory / "draw.usda"
    assert cli(["pattern", "settings", str(stage), "--layer", str(layer), "--scene-resolution", "120x80",
                "--target-image", str(directory / "target.jpg")]) == 0
    return stage, layer


def snapshot(directory: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "directory"
            for p in sorted(directory.iterdir())}


class Server:
    """`serve` in a subprocess; its first stdout line is the page's URL. `browser`: a command that
    stands for the user's browser ($BROWSER, which Python's webbrowser runs with the URL)."""

    def __init__(self, stage: Path, layer: Path, log: Path, browser: str | None = None, cli: list[str] | None = None):
        """`cli`: run `usdfog [cli] draw STAGE --layer LAYER --no-browser` instead (its global options)."""
        code = ("import sys; from pathlib import Path; from usdfog.draw import serve; "
                "sys.exit(serve(Path(sys.argv[1]), layer=Path(sys.argv[2]), port=0, open_browser=sys.argv[3] == '1'))")
        argv = ["-c", code, str(stage), str(layer), "1" if browser else "0"]
        if cli is not None:
            argv = ["-m", "usdfog", *cli, "draw", str(stage), "--layer", str(layer), "--port", "0", "--no-browser"]
        self.log_path = log
        self.log = open(log, "w")
        self.started = time.perf_counter()
        env = {**os.environ, **({"BROWSER": browser} if browser else {})}
        self.proc = subprocess.Popen([sys.executable, *argv], stdout=subprocess.PIPE, stderr=self.log, text=True,
                                     env=env)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: lines.put(self.proc.stdout.readline()), daemon=True).start()
        try:
            self.url = lines.get(timeout=60).strip()
        except queue.Empty:
            self.close()
            raise AssertionError(f"no URL from the server in 60 s; its log: {log.read_text()}")
        assert self.url.startswith("http://127.0.0.1:"), (self.url, log.read_text())
        parts = urllib.parse.urlsplit(self.url)
        self.base = f"{parts.scheme}://{parts.netloc}"
        self.host = parts.netloc
        self.token = urllib.parse.parse_qs(parts.query)["token"][0]

    def request(self, method: str, path: str, body=None, *, token: str | None = "header", host: str | None = None,
                headers: dict | None = None, data: bytes | None = None, full: bool = False):
        """(status, JSON or bytes) of one request; `full`: (status, body, response headers)."""
        url = self.base + path
        headers = dict(headers or {})
        if token == "header":
            headers["Authorization"] = f"Bearer {self.token}"
        elif token == "query":
            url += ("&" if "?" in url else "?") + "token=" + self.token
        elif token is not None:
            headers["Authorization"] = f"Bearer {token}"
        if host is not None:
            headers["Host"] = host
        if body is not None:
            data = json.dumps(body).encode()
        if data is not None:
            headers["Content-Type"] = "application/json"
        req = urllib.request.Request(url, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=30) as response:
                raw, status, got = response.read(), response.status, response.headers
        except urllib.error.HTTPError as exc:
            raw, status, got = exc.read(), exc.code, exc.headers
        decoded = json.loads(raw) if "json" in got.get("Content-Type", "") else raw
        return (status, decoded, got) if full else (status, decoded)

    def close(self) -> int:
        """Ctrl-C, as a user stops it; its exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if not self.log.closed:
            self.log.close()
        return self.proc.returncode


@pytest.fixture
def server(tmp_path):
    stage, layer = example(tmp_path / "shot")
    s = Server(stage, layer, tmp_path / "server.log")
    s.stage, s.layer = stage, layer
    yield s
    s.close()


def cli_error(capsys, argv) -> str:
    """The one line `usdfog` prints on stderr for argv (which must fail)."""
    capsys.readouterr()
    assert cli(argv) != 0
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_api_needs_token_and_own_host_and_writes_only_on_save(server, capsys):
    directory = server.stage.parent
    before = snapshot(directory)
    # The token: in the header or the query; without it, or wrong, 403.
    assert server.request("GET", "/api/state")[0] == 200
    assert server.request("GET", "/api/state", token="query")[0] == 200
    status, body = server.request("GET", "/api/state", token=None)
    assert status == 403 and body["error"].startswith("usdfog: error: ")
    assert server.request("GET", "/api/state", token="wrong")[0] == 403
    assert server.request("GET", "/", token=None)[0] == 403
    assert server.request("GET", "/api/images/target.png", token=None)[0] == 403
    # DNS rebinding: a request for another host name is refused, token or not.
    port = server.host.split(":")[1]
    assert server.request("GET", "/api/state", host=f"evil.example:{port}")[0] == 403
    assert server.request("GET", "/api/state", host=f"localhost:{port}")[0] == 200

    state = server.request("GET", "/api/state")[1]
    assert state["scene"]["size"] == [120, 80] and state["target"]["size"] == [600, 400]
    assert state["patterns"] == [] and state["writes"] == str(server.layer.resolve())
    lamps = [l for l in state["lights"] if l["in_frame"]]
    assert len(lamps) == 3, state["lights"]

    # A bad pattern: 400 and the line the CLI prints for the same input.
    stage, layer = str(server.stage), str(server.layer)
    add = ["pattern", "add", stage]
    cases = [
        ({"kind": "glow", "scene": [[1, 2], [3, 4]], "target": [[1, 2], [3, 4]], "rings": 0},
         add + ["glow", "--scene", "1,2:3,4", "--target", "1,2:3,4", "--rings", "0", "--layer", layer]),
        ({"kind": "fog", "scene": [[1, 2], [3, 4]], "target": [[1, 2], [3, 4]], "name": "9lives"},
         add + ["fog", "--scene", "1,2:3,4", "--target", "1,2:3,4", "--name", "9lives", "--layer", layer]),
        ({"kind": "fog", "scene": [[1, 2]], "target": [[1, 2], [3, 4]]},
         add + ["fog", "--scene", "1,2", "--target", "1,2:3,4", "--layer", layer]),
        ({"kind": "ray", "scene": [[5, 5]], "target": [[1, 2], [3, 4]], "light": "/World/Lights/Nope"},
         add + ["ray", "--light", "/World/Lights/Nope", "--scene", "5,5", "--target", "1,2:3,4", "--layer", layer]),
        ({"kind": "ray", "scene": [[5, 5]], "target": [[1, 2], [3, 4]], "light": "/World/Geometry/Road"},
         add + ["ray", "--light", "/World/Geometry/Road", "--scene", "5,5", "--target", "1,2:3,4", "--layer", layer]),
        ({"kind": "ray", "scene": [[5, 5]], "target": [[1, 2], [3, 4]]},
         add + ["ray", "--scene", "5,5", "--target", "1,2:3,4", "--layer", layer]),
        # No length: what the stage reader refuses too (patterns.coinciding).
        ({"kind": "glow", "scene": [[3, 4], [3, 4]], "target": [[1, 2], [3, 4]]},
         add + ["glow", "--scene", "3,4:3,4", "--target", "1,2:3,4", "--layer", layer]),
        ({"kind": "fog", "scene": [[1, 2], [3, 4]], "target": [[6, 6], [6, 6]]},
         add + ["fog", "--scene", "1,2:3,4", "--target", "6,6:6,6", "--layer", layer]),
        # The rest of usdfog.rules: a point outside its image (either image), too many sample points.
        ({"kind": "glow", "scene": [[0, 0], [130, 0]], "target": [[0, 0], [10, 0]]},
         add + ["glow", "--scene", "0,0:130,0", "--target", "0,0:10,0", "--layer", layer]),
        ({"kind": "fog", "scene": [[1, 2], [3, 4]], "target": [[1, 2], [601, 4]]},
         add + ["fog", "--scene", "1,2:3,4", "--target", "1,2:601,4", "--layer", layer]),
        ({"kind": "glow", "scene": [[1, 2], [3, 4]], "target": [[1, 2], [3, 4]], "rings": 64, "samples": 100},
         add + ["glow", "--scene", "1,2:3,4", "--target", "1,2:3,4", "--rings", "64", "--samples", "100",
                "--layer", layer]),
    ]
    for pattern, argv in cases:
        status, body = server.request("POST", "/api/patterns", pattern)
        assert status == 400, (pattern, body)
        assert "\n" not in body["error"]
        assert body["error"] == cli_error(capsys, argv), pattern
    status, body = server.request("PUT", "/api/settings", {"alpha": -1})
    assert status == 400 and body["error"] == cli_error(capsys, ["pattern", "settings", stage, "--alpha", "-1",
                                                                 "--layer", layer])
    status, body = server.request("PUT", "/api/settings", {"alpha": 0, "beta": 0})    # usdfog.rules.check_weights
    assert status == 400 and body["error"] == cli_error(capsys, ["pattern", "settings", stage, "--alpha", "0",
                                                                 "--beta", "0", "--layer", layer])
    for light in ("/World/Geometry/Road", "/World/Lights/Nope"):     # usdfog.rules.check_fit_lights
        status, body = server.request("PUT", "/api/settings", {"lights": [lamps[0]["path"], light]})
        assert status == 400 and body["error"] == cli_error(capsys, ["pattern", "settings", stage, "--fit-light",
                                                                     lamps[0]["path"], "--fit-light", light,
                                                                     "--layer", layer]), light
    assert snapshot(directory) == before     # the CLI's refusals wrote nothing either

    # Good edits stay in the page until Save.
    lamp = lamps[0]
    status, made = server.request("POST", "/api/patterns", {"kind": "ray", "light": lamp["path"], "scene": [[60, 70]],
                                                            "target": [[300, 150], [300, 350]], "samples": 8})
    assert status == 201 and made["name"] == "ray1" and made["scene_start"] == pytest.approx(lamp["pixel"])
    assert len(made["sample_points"]["scene"]) == 8 and all(made["sample_points"]["kept"])
    status, body = server.request("POST", "/api/patterns", {"kind": "glow", "scene": [[20, 20], [30, 20]],
                                                            "target": [[100, 100], [150, 100]], "name": "halo"})
    assert status == 201 and len(body["sample_points"]["kept"]) == 4 * 16
    # A glow's circles may reach beyond the image (its points may not): those samples are not kept.
    assert server.request("POST", "/api/patterns", {"kind": "glow", "scene": [[10, 10], [30, 10]],
                                                    "target": [[0, 0], [10, 0]]})[1]["sample_points"]["kept"].count(False) > 0
    assert server.request("PUT", "/api/patterns/halo", {"name": "halo2", "rings": 2})[0] == 200
    assert server.request("DELETE", "/api/patterns/glow1")[0] == 200
    assert server.request("DELETE", "/api/patterns/nothere")[0] == 404
    assert server.request("PUT", "/api/settings", {"alpha": 0.5})[0] == 200
    assert [p["name"] for p in server.request("GET", "/api/state")[1]["patterns"]] == ["ray1", "halo2"]
    assert snapshot(directory) == before, "nothing may be written before Save"

    status, saved = server.request("POST", "/api/save")
    assert status == 200 and saved["written"] == str(server.layer.resolve()), saved
    after = snapshot(directory)
    assert set(after) == set(before) and [n for n in after if after[n] != before[n]] == ["draw.usda"]
    capsys.readouterr()
    assert cli(["pattern", "list", stage, "--layer", layer, "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [p["path"] for p in listed["patterns"]] == ["/UsdFogFit/ray1", "/UsdFogFit/halo2"]
    assert listed["alpha"] == 0.5 and listed["scene_resolution"] == [120, 80]
    halo = listed["patterns"][1]
    assert halo["rings"] == 2 and halo["scene_start"] == [20, 20] and halo["target_end"] == [150, 100]
    # A ray's scene start is its light's pixel, the page's, `pattern list`'s and `inspect`'s alike
    # (camera.light_pixel; issue 21: the list showed [0, 0]).
    assert listed["patterns"][0]["scene_start"] == pytest.approx(lamp["pixel"], abs=1e-9)
    assert cli(["inspect", stage, "--layer", layer, "--json"]) == 0
    inspected = {l["path"]: l for l in json.loads(capsys.readouterr().out)["lights"]}
    assert inspected[lamp["path"]]["pixel"] == pytest.approx(lamp["pixel"], abs=1e-9)
    assert inspected[lamp["path"]]["inFrame"] is True
    assert server.close() == 0, "Ctrl-C stops the server with status 0"


def not_blank(path: Path) -> float:
    from PIL import Image

    pixels = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64)
    spread = float(pixels.std())
    assert spread > 8.0, f"{path}: looks blank (pixel spread {spread:.1f})"
    return spread


def test_page_draw_save_fit_compare(server, tmp_path, capsys, closing_note):
    if not CHROMIUM.exists():
        pytest.fail("no /usr/bin/chromium: `./run.sh test` installs it (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    shots = tmp_path / "screenshots"
    shots.mkdir()
    untouched = snapshot(server.stage.parent)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            errors = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(server.url)
            page.wait_for_function("window.usdfog && window.usdfog.ready && window.usdfog.timings.firstScene > 0",
                                   timeout=30000)
            first_preview_ms = page.evaluate("window.usdfog.timings.firstScene")
            # The token has left the address bar (the page's cookie lets it in from here on).
            assert page.url == server.base + "/" and page.evaluate("document.cookie") == "", page.url
            page.screenshot(path=str(shots / "1-opened.png"))
            state = page.evaluate("window.usdfog.state")
            scale = state["target"]["size"][0] / state["scene"]["size"][0]
            lamps = [l for l in state["lights"] if l["in_frame"]]

            def click(side, point):
                x, y = page.evaluate("([s, x, y]) => window.usdfog.toScreen(s, x, y)", [side, *point])
                page.mouse.click(x, y)

            def draw(key, scene, target, count):
                page.keyboard.press(key)
                for point in scene:
                    click("scene", point)
                for point in target:
                    click("target", point)
                page.wait_for_function(f"window.usdfog.state.patterns.length === {count}", timeout=10000)

            centre = [round(c) for c in lamps[0]["pixel"]]
            glow_scene = [centre, [centre[0] + 12, centre[1]]]
            glow_target = [[c * scale for c in q] for q in glow_scene]
            fog_scene = [[60, 78], [62, 50]]
            fog_target = [[c * scale for c in q] for q in fog_scene]
            ray_light = lamps[1]
            ray_end = [round(ray_light["pixel"][0]) + 8, round(ray_light["pixel"][1]) + 30]
            ray_target = [[c * scale for c in ray_light["pixel"]], [c * scale for c in ray_end]]
            draw("g", glow_scene, glow_target, 1)
            draw("f", fog_scene, fog_target, 2)
            page.keyboard.press("r")
            page.select_option("#ray-light", ray_light["path"])
            for point in [ray_end]:
                click("scene", point)
            for point in ray_target:
                click("target", point)
            page.wait_for_function("window.usdfog.state.patterns.length === 3", timeout=10000)
            page.keyboard.press("v")
            # Move the fog line's end on the scene image: drag its handle.
            moved = [66, 46]
            x0, y0 = page.evaluate("([s, x, y]) => window.usdfog.toScreen(s, x, y)", ["scene", *fog_scene[1]])
            x1, y1 = page.evaluate("([s, x, y]) => window.usdfog.toScreen(s, x, y)", ["scene", *moved])
            page.mouse.move(x0, y0)
            page.mouse.down()
            page.mouse.move((x0 + x1) / 2, (y0 + y1) / 2)
            page.mouse.move(x1, y1)
            page.mouse.up()
            fog_scene[1] = moved
            page.wait_for_function("(() => { const p = window.usdfog.state.patterns.find((q) => q.name === 'fog1'); "
                                   "return !p.dragging && Math.abs(p.scene[1][0] - 66) < 1; })()", timeout=10000)
            # Rename a pattern and change a glow's rings in the list.
            page.fill("li[data-name='fog1'] input.name", "road")
            page.press("li[data-name='fog1'] input.name", "Enter")
            page.wait_for_function("window.usdfog.state.patterns[1].name === 'road'", timeout=10000)
            page.fill("li[data-name='glow1'] input.rings", "3")
            page.press("li[data-name='glow1'] input.rings", "Enter")
            page.wait_for_function("window.usdfog.state.patterns[0].rings === 3", timeout=10000)
            page.screenshot(path=str(shots / "2-drawn.png"))
            assert snapshot(server.stage.parent) == untouched, "nothing is written before Save"
            assert _listed(capsys, server) == []

            page.keyboard.press("Control+s")
            page.wait_for_function("window.usdfog.state && window.usdfog.state.dirty === false", timeout=10000)
            page.screenshot(path=str(shots / "3-saved.png"))
            listed = _listed(capsys, server)
            assert [(p["kind"], p["path"]) for p in listed] == [("glow", "/UsdFogFit/glow1"), ("fog", "/UsdFogFit/road"),
                                                              ("ray", "/UsdFogFit/ray1")]
            glow, fog, ray = listed
            assert glow["rings"] == 3
            close = lambda got, want: np.allclose(got, want, atol=1.0)
            assert close([glow["scene_start"], glow["scene_end"]], glow_scene), glow
            assert close([glow["target_start"], glow["target_end"]], glow_target), glow
            assert close([fog["scene_start"], fog["scene_end"]], fog_scene), fog
            assert close([fog["target_start"], fog["target_end"]], fog_target), fog
            assert close(ray["scene_end"], ray_end) and ray["light"] == ray_light["path"], ray
            assert close([ray["target_start"], ray["target_end"]], ray_target), ray

            started = time.perf_counter()
            page.click("#fit")
            page.wait_for_function("!document.querySelector('#compare').hidden && "
                                   "document.querySelector('#img-after').naturalWidth > 0", timeout=60000)
            fit_seconds = time.perf_counter() - started
            page.screenshot(path=str(shots / "4-fitted.png"))
            fit = page.evaluate("window.usdfog.state.fit")
            assert fit["state"] == "done", fit
            assert fit["summary"]["parameters"] and fit["summary"]["status"] in ("converged", "unexplained", "local-minimum", "budget")
            assert fit["summary"]["objective"]["final"] <= fit["summary"]["objective"]["initial"]
            page.keyboard.press("Escape")
            page.screenshot(path=str(shots / "5-back-to-drawing.png"))
            assert not errors, errors
        finally:
            browser.close()
    spreads = {path.name: not_blank(path) for path in sorted(shots.iterdir())}
    timings = server.request("GET", "/api/state")[1]["timings"]
    closing_note("usdfog draw", f"screenshots: {', '.join(str(shots / name) for name in spreads)}")
    closing_note("usdfog draw", f"first preview on the page {first_preview_ms / 1000:.2f} s after navigation "
                 f"(server: quick preview {timings.get('scene_preview_s')} s, fine {timings.get('scene_fine_s')} s "
                 f"after start); fit from the page to the after image shown {fit_seconds:.2f} s "
                 f"(the fit itself {fit['fit_seconds']} s, status {fit['summary']['status']})")


def _listed(capsys, server) -> list[dict]:
    capsys.readouterr()
    assert cli(["pattern", "list", str(server.stage), "--layer", str(server.layer), "--json"]) == 0
    return json.loads(capsys.readouterr().out)["patterns"]


def _ended(processes: list[psutil.Process], timeout: float) -> list[str]:
    """Those of `processes` neither gone nor a zombie (dead, waiting for init to reap it: a server
    killed outright cannot reap its child) after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        left = []
        for process in processes:
            try:
                if process.is_running() and process.status() != psutil.STATUS_ZOMBIE:
                    left.append(f"{process.pid} {process.status()}")
            except psutil.NoSuchProcess:
                pass
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.05)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_the_gl_process_ends_with_the_server_and_never_holds_its_output(tmp_path, signum):
    """`usdfog draw` as a wrapper runs it, its stdout and stderr read to their end: stopped with
    Ctrl-C or SIGTERM (a farm's or a terminal's end; its one line, no resource tracker's "leaked
    semaphore" warning), or killed outright in the middle of the first render (SIGKILL: nothing of
    ours runs), its GL process goes with it (the kernel's parent-death signal) and the pipes close
    at once."""
    stage, layer = example(tmp_path / "shot")
    draw = subprocess.Popen([sys.executable, "-m", "usdfog", "draw", str(stage), "--layer", str(layer), "--no-browser"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert draw.stdout.readline().startswith("http://127.0.0.1:")
        children = psutil.Process(draw.pid).children(recursive=True)
        assert [" ".join(c.cmdline()[1:3]) for c in children] == ["-m usdfog.draw.worker"]
        time.sleep(1.0)                   # the scene image is rendering in the GL process
        draw.send_signal(signum)
        _, err = draw.communicate(timeout=60)      # both pipes at their end: nothing else holds them
    finally:
        draw.kill()
        draw.wait()
    assert draw.returncode == {signal.SIGINT: 130, signal.SIGTERM: 143}.get(signum, -signal.SIGKILL)
    assert _ended(children, timeout=30) == []
    left = list(Path(tempfile.gettempdir()).glob(f"usdfog-draw-{draw.pid}-*"))
    if signum != signal.SIGKILL:
        # Its one line and nothing else (no resource tracker's warning after it), its directory gone.
        last = "usdfog: interrupted (SIGINT)" if signum == signal.SIGINT else "usdfog: terminated (SIGTERM)"
        assert err == f"usdfog: drawing on {stage} (Save writes {layer}); Ctrl-C to stop\n{last}\n", err
        assert left == []
        return
    # Killed outright, it could not remove its temporary directory: the next `usdfog draw` does.
    assert len(left) == 1 and left[0].is_dir()
    again = subprocess.Popen([sys.executable, "-m", "usdfog", "draw", str(stage), "--layer", str(layer), "--no-browser"],
                             stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert again.stdout.readline().startswith("http://127.0.0.1:")
        assert not left[0].exists()
        again.send_signal(signal.SIGINT)
        again.communicate(timeout=60)
    finally:
        again.kill()
        again.wait()



def test_the_patterns_of_the_default_sidecar_can_be_edited_and_deleted(tmp_path, capsys):
    """`usdfog draw STAGE` without --layer saves to the stage's sidecar: the patterns already in it
    (`pattern add`'s) are the page's own, not locked, and PUT and DELETE on them work; Save writes
    the sidecar alone (the stage's file byte-identical)."""
    directory = tmp_path / "shot"
    directory.mkdir()
    for name in ("street_lamps.usda", "look.usda", "target.jpg"):
        shutil.copy(EXAMPLE / name, directory / name)
    stage = directory / "street_lamps.usda"
    sidecar = directory / "street_lamps.patterns.usda"
    assert cli(["pattern", "settings", str(stage), "--scene-resolution", "120x80",
                "--target-image", str(directory / "target.jpg")]) == 0
    for name, scene in (("f1", "10,70:60,40"), ("f2", "20,70:70,40")):
        assert cli(["pattern", "add", str(stage), "fog", "--scene", scene, "--target", "50,350:300,200",
                    "--name", name]) == 0
    before = stage.read_bytes()
    server = Server(stage, sidecar, tmp_path / "server.log")      # the layer `usdfog draw STAGE` saves to
    try:
        state = server.request("GET", "/api/state")[1]
        assert state["writes"] == str(sidecar.resolve())
        assert {p["name"]: p["locked"] for p in state["patterns"]} == {"f1": False, "f2": False}
        edited = {"kind": "fog", "scene": [[12, 72], [62, 42]], "target": [[50, 350], [300, 200]]}
        status, body = server.request("PUT", "/api/patterns/f1", edited)
        assert status == 200 and body["name"] == "f1" and body["scene"] == edited["scene"], body
        status, body = server.request("DELETE", "/api/patterns/f2")
        assert (status, body) == (200, {"deleted": "/UsdFogFit/f2"})
        status, body = server.request("POST", "/api/save")
        assert status == 200, body
    finally:
        server.close()
    capsys.readouterr()
    assert cli(["pattern", "list", str(stage), "--json"]) == 0
    patterns = json.loads(capsys.readouterr().out)["patterns"]
    assert [(p["path"], p["scene_start"], p["scene_end"]) for p in patterns] == [("/UsdFogFit/f1", [12, 72], [62, 42])]
    assert stage.read_bytes() == before


# -- limits, bodies that cannot be taken, and the session left whole -----------------------------------

FOG = {"kind": "fog", "scene": [[10, 70], [60, 40]], "target": [[50, 350], [300, 200]]}


def _raw(server, method, path, data: bytes, **kwargs):
    return server.request(method, path, data=data, **kwargs)


def test_requests_beyond_the_limits_are_refused_and_leave_the_session_whole(server, capsys):
    """What held the session lock for minutes, kept a draft that broke every later state, or ended in
    a 500 with a traceback on the server's stderr (issue 20): each is a 400 or 413 with one line, the
    CLI's where the CLI has the same option, and the session answers as before."""
    stage, layer = str(server.stage), str(server.layer)
    add = ["pattern", "add", stage, "--layer", layer]
    for extra, argv in [
        ({"samples": 100000000}, ["fog", "--samples", "100000000"]),
        ({"samples": 3000000}, ["fog", "--samples", "3000000"]),
        ({"samples": 9223372036854775808}, ["fog", "--samples", "9223372036854775808"]),
        ({"kind": "glow", "rings": 100000, "samples": 100000}, ["glow", "--rings", "100000", "--samples", "100000"]),
        ({"kind": "glow", "rings": 64, "samples": 128}, ["glow", "--rings", "64", "--samples", "128"]),
        ({"name": "ok\n"}, ["fog", "--name", "ok\n"]),
    ]:
        body = {**FOG, **extra}
        status, answer = server.request("POST", "/api/patterns", body)
        assert status == 400, (extra, answer)
        points = [f"{p[0]:g},{p[1]:g}" for p in (body["scene"], body["target"]) for p in [p[0], p[1]]]
        cli_argv = [*add[:3], argv[0], "--scene", ":".join(points[:2]), "--target", ":".join(points[2:]),
                    *add[3:], *argv[1:]]
        assert answer["error"] == cli_error(capsys, cli_argv), extra
    for data, status, said in [
        (json.dumps({**FOG, "samples": 1e308}).encode(), 400, "--samples: Input should be less than or equal to 1024"),
        (json.dumps(FOG)[:-1].encode() + b', "samples": NaN}', 400, "request body: NaN is not JSON"),
        (json.dumps(FOG)[:-1].encode() + b', "samples": 1e400}', 400, "--samples: Input should be a valid integer"),
        (b"[" * 100000, 400, "request body: nested deeper than 32 levels"),
        (json.dumps({**FOG, "name": json.loads("[" * 900 + "]" * 900)}).encode(), 400,
         "request body: nested deeper than 32 levels"),
        (b" " * (1 << 20) + b"{}", 413, "request body: larger than 1048576 bytes"),
        (b"\xff\xfe{}", 400, "request body: not UTF-8 text"),
    ]:
        got, answer = _raw(server, "POST", "/api/patterns", data)
        assert got == status and answer["error"].startswith(f"usdfog: error: {said}"), (data[:60], answer)
    got, answer = _raw(server, "PUT", "/api/settings", b'{"a":' * 50000 + b"1" + b"}" * 50000)
    assert got == 400 and answer["error"] == "usdfog: error: request body: nested deeper than 32 levels"
    status, state = server.request("GET", "/api/state")
    assert status == 200 and state["patterns"] == [] and state["limits"]["samples"] == 1024

    # The stage's limits: sample points in all, then patterns.
    for k in range(16):
        assert server.request("POST", "/api/patterns", {**FOG, "samples": 1024})[0] == 201
    status, answer = server.request("POST", "/api/patterns", {**FOG, "samples": 1})
    assert status == 400 and answer["error"] == ("usdfog: error: /UsdFogFit: with this pattern, its patterns make "
                                                 "16385 sample points in all: at most 16384")
    assert server.request("DELETE", "/api/patterns/fog16")[0] == 200
    for k in range(241):
        assert server.request("POST", "/api/patterns", {**FOG, "samples": 4})[0] == 201
    status, answer = server.request("POST", "/api/patterns", {**FOG, "samples": 4})
    assert status == 400 and answer["error"] == ("usdfog: error: /UsdFogFit: with this pattern, 257 control "
                                                 "patterns: at most 256")
    status, state = server.request("GET", "/api/state")
    assert status == 200 and len(state["patterns"]) == 256
    assert server.close() == 0
    said = server.log_path.read_text().splitlines()
    assert len(said) == 1 and said[0].startswith("usdfog: drawing on "), said    # no traceback, nothing else


def test_a_slow_save_does_not_hold_the_other_requests(server):
    """Save writes the layer outside the session lock: the page's state is answered meanwhile, and
    an edit made while it writes stays on the page (it is not saved yet)."""
    for k in range(30):
        assert server.request("POST", "/api/patterns", {**FOG, "name": f"p{k}"})[0] == 201
    saved = {}
    saving = threading.Thread(target=lambda: saved.update(answer=server.request("POST", "/api/save")))
    saving.start()
    answered_during = 0
    while saving.is_alive():
        status, state = server.request("GET", "/api/state")
        assert status == 200
        answered_during += saving.is_alive()
    saving.join()
    assert saved["answer"][0] == 200 and len(saved["answer"][1]["added"]) == 30
    assert answered_during >= 1, "no state was answered while Save wrote"
    state = server.request("GET", "/api/state")[1]
    assert len(state["patterns"]) == 30 and all(p["saved"] for p in state["patterns"]) and not state["dirty"]


# -- the token: never on a command line, never left in the address ------------------------------------

RECORDER = """#!/bin/sh
printf '%s\\n' "$@" >> "$(dirname "$0")/argv.txt"
"""


def test_the_browser_gets_a_one_time_code_in_a_private_file_and_the_page_a_cookie(tmp_path):
    """The browser is opened with a file only this user can read (its command line, which every
    local user can read in /proc, holds neither the token nor a code that still works); the file
    leads to the page with a one-time code, which sets an HttpOnly, SameSite=Strict cookie and leaves
    the address bar; changes need the page's own Origin."""
    if not CHROMIUM.exists():
        pytest.fail("no /usr/bin/chromium: `./run.sh test` installs it (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    stage, layer = example(tmp_path / "shot")
    recorder = tmp_path / "browser.sh"
    recorder.write_text(RECORDER)
    recorder.chmod(0o755)
    server = Server(stage, layer, tmp_path / "server.log", browser=str(recorder))
    try:
        argv = tmp_path / "argv.txt"
        deadline = time.monotonic() + 60
        while not argv.exists():
            assert time.monotonic() < deadline, "the browser was not opened"
            time.sleep(0.05)
        time.sleep(0.2)
        opened = argv.read_text().splitlines()
        assert len(opened) == 1 and opened[0].startswith("file:///"), opened
        assert server.token not in opened[0] and "once" not in opened[0] and "token" not in opened[0]
        page_file = Path(urllib.parse.urlsplit(opened[0]).path)
        assert page_file.stat().st_mode & 0o777 == 0o600 and page_file.parent.stat().st_mode & 0o777 == 0o700
        once = re.search(r"\?once=([A-Za-z0-9_-]+)", page_file.read_text()).group(1)

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
            try:
                context = browser.new_context()
                page = context.new_page()
                page.goto(opened[0])
                page.wait_for_function("window.usdfog && window.usdfog.ready", timeout=30000)
                assert page.url == server.base + "/", page.url          # no code left in the address
                assert page.evaluate("document.cookie") == ""             # HttpOnly
                cookie = next(c for c in context.cookies() if c["name"] == f"usdfog-draw-{server.host.split(':')[1]}")
                assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
            finally:
                browser.close()
        jar = {"Cookie": f"{cookie['name']}={cookie['value']}"}
        assert server.request("GET", f"/?once={once}", token=None)[0] == 403, "a spent code let a second one in"
        assert server.request("GET", "/api/state", token=None, headers=jar)[0] == 200
        assert server.request("GET", "/api/state", token=None, headers={"Cookie": f"{cookie['name']}=x"})[0] == 403
        origin = {"Origin": server.base}
        assert server.request("POST", "/api/patterns", FOG, token=None, headers={**jar, **origin})[0] == 201
        for headers, why in [(jar, "a change by cookie without an Origin"),
                             ({**jar, "Origin": "http://evil.example"}, "Origin 'http://evil.example': not this page"),
                             ({**jar, **origin, "Sec-Fetch-Site": "cross-site"}, "Sec-Fetch-Site 'cross-site'")]:
            status, answer = server.request("POST", "/api/patterns", FOG, token=None, headers=headers)
            assert status == 403 and answer["error"].startswith(f"usdfog: error: {why}"), answer
        status, answer = server.request("POST", "/api/save", headers={"Origin": "http://evil.example"})
        assert status == 403, "the token does not let another site's page change anything"
        assert server.request("POST", "/api/patterns", FOG)[0] == 201, "scripts: the token, no Origin"
        status, _, headers = server.request("GET", "/", full=True, token="query")
        assert status == 200 and headers["Referrer-Policy"] == "no-referrer"
        assert re.fullmatch(rf"usdfog-draw-\d+=[A-Za-z0-9_-]+; HttpOnly; SameSite=Strict; Path=/", headers["Set-Cookie"])
    finally:
        server.close()
    assert not page_file.parent.exists(), "the server's temporary directory is removed when it ends"


def test_save_when_the_layer_cannot_be_locked(server):
    """A directory where the layer's lock file goes: Save is refused with one line (exit 5's in the
    CLI), writes nothing and leaves no temporary file; the page keeps its pattern, and saves it once
    the lock can be taken."""
    lock = server.layer.with_name(f".{server.layer.name}.usdfog-lock")
    lock.unlink(missing_ok=True)          # the lock file `pattern settings` left (it stays by design)
    lock.mkdir()
    before = snapshot(server.stage.parent)
    assert server.request("POST", "/api/patterns", FOG)[0] == 201
    status, answer = server.request("POST", "/api/save")
    assert status == 400 and answer["error"] == (f"usdfog: error: {lock}: cannot take the lock (a directory is in "
                                                 "its place); remove it")
    assert snapshot(server.stage.parent) == before
    lock.rmdir()
    assert server.request("GET", "/api/state")[1]["dirty"]
    assert server.request("POST", "/api/save")[0] == 200


def _stop_the_gl_process(proc: subprocess.Popen, timeout: float = 60.0) -> psutil.Process:
    """SIGSTOP the GL process of the server `proc` as soon as it has started Python (before it can
    render anything): it stands for a machine so loaded that the first render takes minutes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for child in psutil.Process(proc.pid).children():
            try:
                if "usdfog.draw.worker" in child.cmdline():
                    child.send_signal(signal.SIGSTOP)
                    return child
            except psutil.Error:
                pass
        time.sleep(0.005)
    raise AssertionError("the server started no GL process")


def test_the_page_shows_patterns_target_and_settings_before_any_render(tmp_path):
    """A stage with two saved patterns, its scene image not rendered yet (the GL process stopped
    before it could render): the page shows the patterns, the target image, the lights and the fit
    settings at once, the scene as "rendering…"; the scene image comes when the render does."""
    if not CHROMIUM.exists():
        pytest.fail("no /usr/bin/chromium: `./run.sh test` installs it (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    stage, layer = example(tmp_path / "shot")
    for argv in (["glow", "--scene", "40,30:52,30", "--target", "200,150:260,150", "--name", "halo"],
                 ["fog", "--scene", "10,70:60,40", "--target", "50,350:300,200", "--name", "haze"]):
        assert cli(["pattern", "add", str(stage), argv[0], *argv[1:], "--layer", str(layer)]) == 0
    code = ("import sys; from pathlib import Path; from usdfog.draw import serve; "
            "sys.exit(serve(Path(sys.argv[1]), layer=Path(sys.argv[2]), port=0, open_browser=False))")
    log = tmp_path / "server.log"
    proc = subprocess.Popen([sys.executable, "-c", code, str(stage), str(layer)], stdout=subprocess.PIPE,
                            stderr=open(log, "w"), text=True)
    gl = None
    try:
        gl = _stop_the_gl_process(proc)
        url = proc.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:"), log.read_text()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page()
                page.goto(url)
                page.wait_for_function("window.usdfog && window.usdfog.ready", timeout=30000)
                state = page.evaluate("window.usdfog.state")
                assert not any(k.startswith("scene") for k in state["images"]), "the GL process rendered"
                assert page.eval_on_selector_all("#patterns li.pattern", "l => l.map(e => e.dataset.name)") == \
                    ["halo", "haze"]
                assert page.evaluate("window.usdfog.shown('target')") is True
                assert page.evaluate("window.usdfog.shown('scene')") is False
                assert page.text_content("#scene-quality") == "rendering…"
                assert page.input_value("#alpha") != "" and page.input_value("#beta") != ""
                assert page.eval_on_selector_all("#lights li", "l => l.length") == len(state["lights"]) > 0
                gl.send_signal(signal.SIGCONT)
                page.wait_for_function("window.usdfog.shown('scene')", timeout=60000)
                assert page.text_content("#scene-quality") in ("quick preview", "fine")
            finally:
                browser.close()
    finally:
        if gl is not None:
            with contextlib.suppress(psutil.Error):
                gl.send_signal(signal.SIGCONT)
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    said = log.read_text().splitlines()
    assert proc.returncode == 0 and len(said) == 1 and said[0].startswith("usdfog: drawing on "), said


def _png(data: bytes) -> np.ndarray:
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.float64) / 255.0


def _fine_scene(server: Server, timeout: float = 300.0) -> np.ndarray:
    """The page's scene image at the default tolerance, once its GL process has made it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status, body = server.request("GET", "/api/images/scene.png?quality=fine")
        if status == 200:
            return _png(body)
        time.sleep(0.5)
    raise AssertionError(f"no fine scene image in {timeout:.0f} s; the server's log: {server.log_path.read_text()}")


def test_the_page_renders_and_shows_the_target_for_the_display_the_command_line_chose(tmp_path, capsys):
    """`usdfog --display ... draw` (issue 22): the page's GL process renders the scene image, and the
    page shows the target, for that display, as `usdfog --display ... render` writes it; before, the
    choice was a global of the CLI's process that the GL process never had, and the page stayed sRGB."""
    from usdfog import images

    stage, layer = example(tmp_path / "shot")
    p3 = ["--display", "Display P3 - Display"]
    page, cli_render = {}, {}
    for name, options in (("default", []), ("p3", p3)):
        server = Server(stage, layer, tmp_path / f"{name}.log", cli=options)
        try:
            page[name] = _fine_scene(server)
            status, target = server.request("GET", "/api/images/target.png")
            assert status == 200
            page[name + " target"] = _png(target)
        finally:
            server.close()      # Ctrl-C: `usdfog` says "interrupted", exit 130
        out = tmp_path / f"{name}.png"      # what `render --preview` writes last: the same frame
        assert cli([*options, "render", str(stage), "--layer", str(layer), "--resolution", "120x80", "--preview",
                    "-o", str(out)]) == 0
        from PIL import Image

        cli_render[name] = np.asarray(Image.open(out).convert("RGB"), dtype=np.float64) / 255.0
    # The CLI's two renders differ (P3's wider primaries: other, less saturated values) ...
    assert np.abs(cli_render["p3"] - cli_render["default"]).max() > 4 / 255
    # ... and the page's are the CLI's, display for display (8-bit rounding apart).
    for name in ("default", "p3"):
        assert np.abs(page[name] - cli_render[name]).max() <= 1 / 255 + 1e-9, name
    # The target the page shows is read for the display too (what the fit compares the scene with).
    target = tmp_path / "shot" / "target.jpg"
    for name, colour in (("default", images.DEFAULT), ("p3", images.chosen(display_name="Display P3 - Display"))):
        expected = np.clip(np.floor(images.read_target(target, colour=colour).display * 255 + 0.5), 0, 255) / 255
        assert np.abs(page[name + " target"] - expected).max() <= 1e-6, name     # float32 against /255
    assert np.abs(page["p3 target"] - page["default target"]).max() > 4 / 255
