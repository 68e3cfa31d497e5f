"""`usdfog draw`: the server's API and its safety checks, and the page in a real headless Chromium
(Debian's `chromium`, driven by Playwright): draw one pattern of each kind with the mouse, save,
check the stage with `usdfog pattern list --json`, fit from the page and see the after image.

The server runs as `usdfog draw` does, through `usdfog.draw.serve`, in a subprocess on a free port
of 127.0.0.1, over a copy of the street-lamps example with a 120x80 scene image."""

from __future__ import annotations

import hashlib
import json
import queue
import shutil
import signal
import subprocess
import sys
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
NOTES: list[str] = []        # the closing note: screenshots and timings


@pytest.fixture(scope="module", autouse=True)
def closing_note(request):
    class Note:
        def pytest_terminal_summary(self, terminalreporter):
            if NOTES:
                terminalreporter.section("usdfog draw")
                for line in NOTES:
                    terminalreporter.write_line(line)

    if not request.config.pluginmanager.has_plugin("usdfog-draw-note"):
        request.config.pluginmanager.register(Note(), "usdfog-draw-note")
    yield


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
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(directory.iterdir())}


class Server:
    """`serve` in a subprocess; its first stdout line is the page's URL."""

    def __init__(self, stage: Path, layer: Path, log: Path):
        code = ("import sys; from pathlib import Path; from usdfog.draw import serve; "
                "sys.exit(serve(Path(sys.argv[1]), layer=Path(sys.argv[2]), port=0, open_browser=False))")
        self.log = open(log, "w")
        self.started = time.perf_counter()
        self.proc = subprocess.Popen([sys.executable, "-c", code, str(stage), str(layer)], stdout=subprocess.PIPE,
                                     stderr=self.log, text=True)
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

    def request(self, method: str, path: str, body=None, *, token: str | None = "header", host: str | None = None):
        url = self.base + path
        headers = {}
        if token == "header":
            headers["Authorization"] = f"Bearer {self.token}"
        elif token == "query":
            url += ("&" if "?" in url else "?") + "token=" + self.token
        elif token is not None:
            headers["Authorization"] = f"Bearer {token}"
        if host is not None:
            headers["Host"] = host
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        req = urllib.request.Request(url, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=30) as response:
                raw, status, kind = response.read(), response.status, response.headers.get("Content-Type", "")
        except urllib.error.HTTPError as exc:
            raw, status, kind = exc.read(), exc.code, exc.headers.get("Content-Type", "")
        return status, (json.loads(raw) if "json" in kind else raw)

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
        ({"kind": "ray", "scene": [[5, 5]], "target": [[1, 2], [3, 4]]},
         add + ["ray", "--scene", "5,5", "--target", "1,2:3,4", "--layer", layer]),
        # No length: what the stage reader refuses too (patterns.coinciding).
        ({"kind": "glow", "scene": [[3, 4], [3, 4]], "target": [[1, 2], [3, 4]]},
         add + ["glow", "--scene", "3,4:3,4", "--target", "1,2:3,4", "--layer", layer]),
        ({"kind": "fog", "scene": [[1, 2], [3, 4]], "target": [[6, 6], [6, 6]]},
         add + ["fog", "--scene", "1,2:3,4", "--target", "6,6:6,6", "--layer", layer]),
    ]
    for pattern, argv in cases:
        status, body = server.request("POST", "/api/patterns", pattern)
        assert status == 400, (pattern, body)
        assert "\n" not in body["error"]
        assert body["error"] == cli_error(capsys, argv), pattern
    status, body = server.request("PUT", "/api/settings", {"alpha": -1})
    assert status == 400 and body["error"] == cli_error(capsys, ["pattern", "settings", stage, "--alpha", "-1",
                                                                 "--layer", layer])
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
    assert server.request("POST", "/api/patterns", {"kind": "glow", "scene": [[0, 0], [130, 0]],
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
    assert server.close() == 0, "Ctrl-C stops the server with status 0"


def not_blank(path: Path) -> float:
    from PIL import Image

    pixels = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64)
    spread = float(pixels.std())
    assert spread > 8.0, f"{path}: looks blank (pixel spread {spread:.1f})"
    return spread


def test_page_draw_save_fit_compare(server, tmp_path, capsys):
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
    NOTES.append(f"screenshots: {', '.join(str(shots / name) for name in spreads)}")
    NOTES.append(f"first preview on the page {first_preview_ms / 1000:.2f} s after navigation "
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


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGKILL])
def test_the_gl_process_ends_with_the_server_and_never_holds_its_output(tmp_path, signum):
    """`usdfog draw` as a wrapper runs it, its stdout and stderr read to their end: stopped with
    Ctrl-C, or killed outright in the middle of the first render (SIGKILL: nothing of ours runs),
    its GL process goes with it (the kernel's parent-death signal) and the pipes close at once."""
    stage, layer = example(tmp_path / "shot")
    draw = subprocess.Popen([sys.executable, "-m", "usdfog", "draw", str(stage), "--layer", str(layer), "--no-browser"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert draw.stdout.readline().startswith("http://127.0.0.1:")
        children = psutil.Process(draw.pid).children(recursive=True)
        assert [" ".join(c.cmdline()[1:3]) for c in children] == ["-m usdfog.draw.worker"]
        time.sleep(1.0)                   # the scene image is rendering in the GL process
        draw.send_signal(signum)
        draw.communicate(timeout=60)      # both pipes at their end: nothing else holds them
    finally:
        draw.kill()
        draw.wait()
    assert draw.returncode == (130 if signum == signal.SIGINT else -signal.SIGKILL)
    assert _ended(children, timeout=30) == []

