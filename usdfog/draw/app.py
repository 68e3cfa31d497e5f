"""The draw server: a Starlette app over a `Session` (the drafts) and a `Worker` (renders and fits).

Safe by default: the server listens on 127.0.0.1 only; every request whose Host header is not the
server's own address is refused (DNS rebinding), and every request but the page's static files
needs the session's random token, as `Authorization: Bearer TOKEN` or `?token=TOKEN` (403 without).
Nothing is written to the stage or its layers but by `POST /api/save`.

The API (README, "Drawing patterns"):

| request | does |
|---|---|
| `GET /api/state` | stage, target, scene resolution, lights and their projected pixels, patterns with their samples, settings, images, fit |
| `POST /api/patterns` | add a pattern: `kind`, `name`, `scene`, `target`, `light`, `rings`, `samples`, `weight` (400: the CLI's message) |
| `PUT /api/patterns/NAME` | replace (or rename) a pattern, fields as for POST; those left out are kept |
| `DELETE /api/patterns/NAME` | delete a pattern |
| `PUT /api/settings` | `target_colorspace`, `lights` (to fit; [] for all), `alpha`, `beta` |
| `POST /api/save` | write the page's patterns and settings to the stage's root layer or `--layer` |
| `POST /api/fit`, `GET /api/fit`, `DELETE /api/fit` | start a fit of what the page holds, poll it, stop it |
| `GET /api/events` | server-sent events: `image` (a scene, before or after image is ready), `fit` (progress), `state` |
| `GET /api/images/NAME.png` | `scene` (the finest ready; `?quality=preview`), `target`, `before`, `after` |
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import pathlib
import secrets
import tempfile
import threading
import time
import urllib.parse

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from ..errors import UsdFogError
from .session import Conflict, RequestError, Session
from .worker import GLProcess, Worker, png_bytes

STATIC = pathlib.Path(__file__).parent / "static"
PROGRESS_INTERVAL = 0.1      # seconds between fit progress events


def _line(message: str) -> str:
    return " ".join(str(message).split())


def error(status: int, message: str) -> JSONResponse:
    """An API error: the one line `usdfog` would print for it."""
    return JSON({"error": f"usdfog: error: {_line(message)}"}, status_code=status)


class Guard:
    """ASGI middleware: Host header and token checks before anything else runs."""

    def __init__(self, app, server: "DrawServer"):
        self.app, self.server = app, server

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        host = headers.get("host", "")
        if host.lower() not in self.server.hosts:
            return await self._refuse(scope, receive, send, f"Host {host!r}: not this server's address "
                                      f"({self.server.address}); refused")
        path = scope["path"]
        if not path.startswith("/static/"):
            query = urllib.parse.parse_qs(scope.get("query_string", b"").decode("latin-1"))
            given = query.get("token", [""])[-1]
            auth = headers.get("authorization", "")
            if auth.lower().startswith("bearer "):
                given = auth[7:].strip()
            if not secrets.compare_digest(given.encode(), self.server.token.encode()):
                return await self._refuse(scope, receive, send, "missing or wrong token: open the URL that "
                                          "`usdfog draw` printed (it carries ?token=)")
        return await self.app(scope, receive, send)

    @staticmethod
    async def _refuse(scope, receive, send, message):
        await error(403, message)(scope, receive, send)


class DrawServer:
    def __init__(self, session: Session, token: str, port: int):
        self.session, self.token, self.port = session, token, port
        self.address = f"127.0.0.1:{port}"
        self.hosts = {self.address, f"localhost:{port}"}
        self.url = f"http://{self.address}/?token={token}"
        self.worker = Worker()
        self.gl = GLProcess()
        self.images: dict[str, tuple[bytes, int]] = {}     # name -> (PNG, version)
        self.versions = 0
        self.lock = threading.RLock()
        self.subscribers: set[asyncio.Queue] = set()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.started = time.perf_counter()
        self.timings: dict[str, float] = {}
        self.fit = {"state": "idle"}
        self.fits = 0
        self._tmp = tempfile.TemporaryDirectory(prefix="usdfog-draw-", ignore_cleanup_errors=True)
        self._target_png: tuple[str, bytes] | None = None
        self.on_ready = None          # called once the server accepts requests
        self.render_error: str | None = None

    # -- events -------------------------------------------------------------------------------------

    def publish(self, kind: str, data: dict):
        """Send an event to every open /api/events stream (from any thread)."""
        if self.loop is None:
            return
        event = {"type": kind, **data}
        self.loop.call_soon_threadsafe(self._broadcast, event)

    def _broadcast(self, event):
        for queue in list(self.subscribers):
            queue.put_nowait(event)

    # -- renders (on the worker) ---------------------------------------------------------------------

    def _store(self, name: str, png: bytes):
        with self.lock:
            self.versions += 1
            self.images[name] = (png, self.versions)
            version = self.versions
        self.publish("image", {"name": name, "version": version})

    def _scene_inputs(self):
        session = self.session
        with session.lock:
            layers = [session.layer] if session.layer is not None and session.layer.exists() else []
            return session.stage, layers, session.scene.camera.path, session.size

    def _render_scene(self):
        """The scene image, progressively (worker `_render_progressive`): the coarse frame as
        `scene_preview`, then the frame at the default tolerance as `scene_fine`."""
        stage, layers, camera, size = self._scene_inputs()

        def on_frame(level, png):
            self.timings["scene_preview_s"] = round(time.perf_counter() - self.started, 3)
            self._store("scene_preview", png)
        try:
            png = self.gl.call("render_progressive", stage, layers, camera, size, progress=on_frame)
        except UsdFogError as exc:
            self.render_error = f"usdfog: error: {_line(exc)}"
            self.publish("error", {"error": self.render_error})
            return
        if png is not None:
            self.timings["scene_fine_s"] = round(time.perf_counter() - self.started, 3)
            self._store("scene_fine", png)

    def start_renders(self):
        self.worker.submit(self._render_scene)

    # -- fit (on the worker) -------------------------------------------------------------------------

    def _progress(self, n, objective):
        now = time.perf_counter()
        with self.lock:
            self.fit.update(evaluations=int(n), objective=float(objective))
            due = now - self.fit.get("_published", 0.0) >= PROGRESS_INTERVAL
            if due:
                self.fit["_published"] = now
        if due:
            self.publish("fit", self.fit_json())

    def _fit(self, number: int, directory: pathlib.Path, layers: list[pathlib.Path]):
        session = self.session
        started = time.perf_counter()
        with self.lock:
            self.fit.update(state="running", started=time.time())
        self.publish("fit", self.fit_json())
        try:
            with session.lock:
                colorspace = session.settings["target_colorspace"] or None
                stage, target, camera, size = session.stage, session.target_path, session.scene.camera.path, session.size
            out = directory / "fit.usda"
            fields = dict(stage=stage, layers=[str(p) for p in layers], target=target,
                          target_colorspace=colorspace, out=out)
            summary = self.gl.call("fit", fields, progress=self._progress)
            fitted = time.perf_counter() - started
            with self.lock:
                self.fit.update(state="rendering", summary=summary, fit_seconds=round(fitted, 3))
            self.publish("fit", self.fit_json())
            # The after image as the scene image is made: the coarse frame to compare at once (the
            # fit is done then), then the frame at the default tolerance.
            after = (stage, [out, *layers], camera, size)
            with self.lock:
                if "scene_fine" in self.images:
                    self.images["before"] = self.images["scene_fine"]
            shown = []

            def on_frame(level, png):
                self._store("after", png)
                with self.lock:
                    self.fit.update(state="done", seconds=round(time.perf_counter() - started, 3), layer=str(out))
                    self.timings["fit_s"] = round(fitted, 3)
                    self.timings["fit_to_after_preview_s"] = self.fit["seconds"]
                self.publish("fit", self.fit_json())
                shown.append(level)
            png = self.gl.call("render_progressive", *after, progress=on_frame)
        except UsdFogError as exc:
            if shown:     # the fit is done; only its finer after image failed
                self.render_error = f"usdfog: error: {_line(exc)}"
                self.publish("error", {"error": self.render_error})
                return
            with self.lock:
                self.fit.update(state="error", error=f"usdfog: error: {_line(exc)}")
            self.publish("fit", self.fit_json())
            return
        except Exception as exc:  # a bug: one line, as the CLI says it
            with self.lock:
                self.fit.update(state="error", error=f"usdfog: internal error: {type(exc).__name__}: {_line(exc)}")
            self.publish("fit", self.fit_json())
            return
        if png is not None:
            self._store("after", png)
            self.timings["fit_to_after_fine_s"] = round(time.perf_counter() - started, 3)

    def fit_json(self) -> dict:
        with self.lock:
            return {k: v for k, v in self.fit.items() if not k.startswith("_")}

    def start_fit(self) -> dict:
        with self.lock:
            if self.fit["state"] in ("queued", "running", "rendering"):
                raise Conflict("a fit is already running (DELETE /api/fit stops it)")
            self.fits += 1
            number = self.fits
            directory = pathlib.Path(self._tmp.name) / f"fit{number}"
            directory.mkdir()
        layers = self.session.fit_layers(directory)
        with self.lock:
            self.gl.cancel.clear()
            self.images.pop("after", None)
            self.fit = {"state": "queued", "number": number, "evaluations": 0, "objective": None}
        self.worker.submit(self._fit, number, directory, layers)
        return self.fit_json()

    def stop_fit(self) -> dict:
        self.gl.cancel.set()
        return self.fit_json()

    # -- state ---------------------------------------------------------------------------------------

    def state(self) -> dict:
        state = self.session.state()
        with self.lock:
            state["images"] = {name: version for name, (_, version) in self.images.items()}
            state["fit"] = self.fit_json()
            state["timings"] = dict(self.timings)
            state["render_error"] = self.render_error
        return state

    def image(self, name: str, quality: str | None) -> bytes | None:
        with self.lock:
            if name == "scene":
                order = ["scene_preview"] if quality == "preview" else (
                    ["scene_fine"] if quality == "fine" else ["scene_fine", "scene_preview"])
                for key in order:
                    if key in self.images:
                        return self.images[key][0]
                return None
            if name in ("before", "after"):
                entry = self.images.get(name)
                return entry[0] if entry else None
        if name == "target":
            session = self.session
            with session.lock:
                key, display = session.target.colorspace, session.target.display
            cached = self._target_png
            if cached is None or cached[0] != key:
                cached = self._target_png = (key, png_bytes(display))
            return cached[1]
        return None

    def close(self):
        self.gl.close()
        self._tmp.cleanup()


# -- routes ------------------------------------------------------------------------------------------

def build_app(server: DrawServer) -> Guard:
    session = server.session

    async def run(fn, *args):
        """Call a session method off the event loop; map its errors to HTTP."""
        try:
            return await asyncio.to_thread(fn, *args)
        except RequestError as exc:
            raise _Http(400, str(exc)) from None
        except LookupError as exc:
            raise _Http(404, exc.args[0]) from None
        except Conflict as exc:
            raise _Http(409, str(exc)) from None
        except UsdFogError as exc:
            raise _Http(400, str(exc)) from None

    async def body(request: Request):
        raw = await request.body()
        try:
            return json.loads(raw or b"null")
        except ValueError as exc:
            raise _Http(400, f"request body: not JSON ({exc})") from None

    async def index(request: Request):
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def state(request: Request):
        return JSON(await asyncio.to_thread(server.state))

    async def patterns(request: Request):
        if request.method == "GET":
            return JSON((await asyncio.to_thread(server.state))["patterns"])
        pattern = await run(session.add, await body(request))
        return JSON(pattern, status_code=201)

    async def pattern(request: Request):
        name = request.path_params["name"]
        if request.method == "DELETE":
            return JSON({"deleted": await run(session.delete, name)})
        return JSON(await run(session.replace, name, await body(request)))

    async def settings(request: Request):
        if request.method == "GET":
            return JSON((await asyncio.to_thread(server.state))["settings"])
        return JSON(await run(session.configure, await body(request)))

    async def save(request: Request):
        done = await run(session.save)
        server.publish("state", {})
        return JSON(done)

    async def fit(request: Request):
        if request.method == "GET":
            return JSON(server.fit_json())
        if request.method == "DELETE":
            return JSON(server.stop_fit())
        return JSON(await run(server.start_fit), status_code=202)

    async def image(request: Request):
        name = request.path_params["name"]
        png = await asyncio.to_thread(server.image, name, request.query_params.get("quality"))
        if png is None:
            return error(404, f"image {name!r}: not ready (or no such image: scene, target, before, after)")
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    async def events(request: Request):
        queue: asyncio.Queue = asyncio.Queue()
        server.subscribers.add(queue)

        async def stream():
            try:
                yield "retry: 1000\n\n"
                while True:
                    try:
                        event = await asyncio.wait_for(queue.get(), 10.0)
                    except asyncio.TimeoutError:
                        yield ": keep-alive\n\n"
                        continue
                    yield f"event: {event['type']}\ndata: {json.dumps(finite(event))}\n\n"
            finally:
                server.subscribers.discard(queue)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    @contextlib.asynccontextmanager
    async def lifespan(app):
        server.loop = asyncio.get_running_loop()
        server.start_renders()
        if server.on_ready is not None:
            server.on_ready()
        yield
        server.loop = None

    async def http_error(request: Request, exc: "_Http"):
        return error(exc.status, exc.message)

    async def internal_error(request: Request, exc: Exception):
        return JSON({"error": f"usdfog: internal error: {type(exc).__name__}: {_line(exc)}"}, status_code=500)

    routes = [
        Route("/", index),
        Route("/api/state", state),
        Route("/api/patterns", patterns, methods=["GET", "POST"]),
        Route("/api/patterns/{name}", pattern, methods=["PUT", "DELETE"]),
        Route("/api/settings", settings, methods=["GET", "PUT"]),
        Route("/api/save", save, methods=["POST"]),
        Route("/api/fit", fit, methods=["GET", "POST", "DELETE"]),
        Route("/api/events", events),
        Route("/api/images/{name}.png", image),
        Mount("/static", StaticFiles(directory=str(STATIC)), name="static"),
    ]
    app = Starlette(routes=routes, lifespan=lifespan,
                    exception_handlers={_Http: http_error, Exception: internal_error})
    return Guard(app, server)


class _Http(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status, self.message = status, message


def finite(value):
    """JSON as browsers parse it: non-finite floats (an infinite uncertainty) become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return value


class JSON(JSONResponse):
    def render(self, content) -> bytes:
        return json.dumps(finite(content), separators=(",", ":")).encode()

