"""The draw server: a Starlette app over a `Session` (the drafts) and a `Worker` (renders and fits).

Safe by default (README, "Drawing patterns", the threat model): the server listens on 127.0.0.1
only; every request whose Host header is not the server's own address is refused (DNS rebinding);
every request but the page's static files needs one of

- the session's token, as `Authorization: Bearer TOKEN` or `?token=TOKEN` (scripts: the URL that
  `usdfog draw --no-browser` prints);
- the page's cookie, `usdfog-draw-PORT` (HttpOnly, SameSite=Strict), which `GET /` sets when it is
  opened with the token or with a one-time code (`?once=CODE`, spent at its first use: the browser
  is opened with a 0600 file that leads to it, so that neither the token nor a live code is on a
  command line), and which the page then takes out of its address (history.replaceState);

and a request that changes anything (POST, PUT, DELETE) from a browser must come from the page
itself: its Origin (and Sec-Fetch-Site) is checked, and a cookie alone without an Origin is refused.
Nothing is written to the stage or its layers but by `POST /api/save`.

Every request is answered: a body over MAX_BODY_BYTES is 413, one that is not JSON or nests deeper
than MAX_JSON_DEPTH 400 (usdfog.limits), an unexpected error a 500 with one line (never a
traceback on stderr); the work a request starts that can take long (renders, fits, Save's writing)
runs off the event loop and outside the session lock.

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
import http.cookies
import json
import math
import os
import pathlib
import secrets
import threading
import time
import urllib.parse

from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from ..errors import UsdFogError
from ..limits import MAX_BODY_BYTES, JSONError, load_json
from ..outputs import private_directory
from .session import Conflict, RequestError, Session
from .worker import GLProcess, Worker

STATIC = pathlib.Path(__file__).parent / "static"
PROGRESS_INTERVAL = 0.1      # seconds between fit progress events
ONCE_SECONDS = 600.0         # how long a one-time code (the browser's way in) stays good, unused
SAFE_METHODS = ("GET", "HEAD")
DRAIN_BYTES = 8 * MAX_BODY_BYTES     # a body this much larger is refused unread


def _line(message: str) -> str:
    return " ".join(str(message).split())


def error(status: int, message: str) -> JSONResponse:
    """An API error: the one line `usdfog` would print for it."""
    return JSON({"error": f"usdfog: error: {_line(message)}"}, status_code=status)


def internal(exc: BaseException) -> JSONResponse:
    """A bug: HTTP 500 with one line, as the CLI says it (nothing on stderr)."""
    return JSON({"error": f"usdfog: internal error: {type(exc).__name__}: {_line(exc)[:300]}"}, status_code=500)


class Guard:
    """ASGI middleware: the Host header, then the token, cookie or one-time code, then (for a
    request that changes anything) its Origin, before anything else runs; and whatever the app
    raises answered as a 500 of one line here, never left to the server to print."""

    def __init__(self, app, server: "DrawServer"):
        self.app, self.server = app, server

    async def __call__(self, scope, receive, send):
        if scope["type"] == "lifespan":
            return await self.app(scope, receive, send)
        if scope["type"] != "http":      # no websockets here
            return
        started = False

        async def sending(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                message = dict(message, headers=[*message.get("headers", []), *self.server.headers(cookie)])
            await send(message)

        cookie = False
        try:
            refusal, cookie = self._check(scope)
            if refusal is not None:
                return await error(403, refusal)(scope, receive, sending)
            await self.app(scope, receive, sending)
        except Exception as exc:          # a bug anywhere below: one line to the client, none on stderr
            if not started:
                await internal(exc)(scope, receive, sending)

    def _check(self, scope) -> tuple[str | None, bool]:
        """(why the request is refused, or None; whether the response sets the page's cookie)."""
        server = self.server
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        host = headers.get("host", "")
        if host.lower() not in server.hosts:
            return f"Host {host[:80]!r}: not this server's address ({server.address}); refused", False
        path = scope["path"]
        if path.startswith("/static/"):
            return None, False
        query = urllib.parse.parse_qs(scope.get("query_string", b"").decode("latin-1"))
        given = query.get("token", [""])[-1]
        auth = headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            given = auth[7:].strip()
        by_token = secrets.compare_digest(given.encode(), server.token.encode())
        by_cookie = server.has_cookie(headers.get("cookie", ""))
        by_once = path == "/" and server.spend_once(query.get("once", [""])[-1])
        if not (by_token or by_cookie or by_once):
            return ("missing or wrong token: open the URL that `usdfog draw` printed (it carries ?token=), or "
                    "send Authorization: Bearer TOKEN"), False
        if scope["method"] not in SAFE_METHODS:
            origin, site = headers.get("origin"), headers.get("sec-fetch-site")
            if origin is not None and origin not in server.origins:
                return f"Origin {origin[:80]!r}: not this page ({server.origin}); refused", False
            if site is not None and site not in ("same-origin", "none"):
                return f"Sec-Fetch-Site {site[:40]!r}: a request from another site; refused", False
            if origin is None and not by_token:
                return "a change by cookie without an Origin: refused (scripts send the token)", False
        return None, path == "/" and (by_once or (by_token and "token" in query))


class DrawServer:
    def __init__(self, session: Session, token: str, port: int):
        self.session, self.token, self.port = session, token, port
        self.address = f"127.0.0.1:{port}"
        self.hosts = {self.address, f"localhost:{port}"}
        self.origin = f"http://{self.address}"
        self.origins = {self.origin, f"http://localhost:{port}"}
        self.url = f"{self.origin}/?token={token}"
        self.cookie_name = f"usdfog-draw-{port}"     # cookies ignore ports: one name per server
        self._cookie = secrets.token_urlsafe(32)
        self._once: dict[str, float] = {}           # one-time code -> when it stops being good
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
        # Removed when the server ends; one that a killed server left is removed by the next.
        self._tmp = private_directory("usdfog-draw-")
        self.on_ready = None          # called once the server accepts requests
        self.render_error: str | None = None

    # -- who may ask --------------------------------------------------------------------------------

    def once(self) -> str:
        """A new one-time code: `GET /?once=CODE` sets the page's cookie, once, within ONCE_SECONDS."""
        code = secrets.token_urlsafe(24)
        with self.lock:
            self._once[code] = time.monotonic() + ONCE_SECONDS
        return code

    def spend_once(self, code: str) -> bool:
        if not code:
            return False
        with self.lock:
            due = self._once.pop(code, None)
        return due is not None and time.monotonic() < due

    def has_cookie(self, header: str) -> bool:
        try:
            jar = http.cookies.SimpleCookie(header)
        except http.cookies.CookieError:
            return False
        morsel = jar.get(self.cookie_name)
        return morsel is not None and secrets.compare_digest(morsel.value.encode(), self._cookie.encode())

    def headers(self, cookie: bool) -> list[tuple[bytes, bytes]]:
        """Headers every response carries (no Referer with the page's address and its token), and the
        page's cookie where it is being handed out."""
        out = [(b"referrer-policy", b"no-referrer"), (b"x-content-type-options", b"nosniff")]
        if cookie:
            out.append((b"set-cookie", f"{self.cookie_name}={self._cookie}; HttpOnly; SameSite=Strict; "
                                       "Path=/".encode()))
        return out

    def browser_page(self) -> pathlib.Path:
        """A file only this user can read that leads the browser to the page with a one-time code:
        what the browser is opened with, so that its command line (which every local user can read
        in /proc) holds no secret that still works."""
        url = f"{self.origin}/?once={self.once()}"
        page = pathlib.Path(self._tmp.name) / "open.html"
        fd = os.open(page, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(f'<!doctype html><meta charset="utf-8"><meta name="referrer" content="no-referrer">'
                    f'<meta http-equiv="refresh" content="0;url={url}"><title>usdfog draw</title>'
                    f'<a href="{url}">usdfog draw</a>\n')
        return page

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
            return session.stage, layers, session.scene.camera.path, session.size, session.colour

    def _render_scene(self):
        """The scene image, progressively (worker `_render_progressive`): the coarse frame as
        `scene_preview`, then the frame at the default tolerance as `scene_fine`."""
        stage, layers, camera, size, colour = self._scene_inputs()

        def on_frame(level, png):
            self.timings["scene_preview_s"] = round(time.perf_counter() - self.started, 3)
            self._store("scene_preview", png)
        try:
            png = self.gl.call("render_progressive", stage, layers, camera, size, colour, progress=on_frame)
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

    def _fit(self, number: int, directory: pathlib.Path, edits):
        session = self.session
        started = time.perf_counter()
        with self.lock:
            self.fit.update(state="running", started=time.time())
        self.publish("fit", self.fit_json())
        try:
            layers = session.write_fit_layers(directory, edits)
            with session.lock:
                colorspace = session.settings["target_colorspace"] or None
                stage, target, camera, size = session.stage, session.target_path, session.scene.camera.path, session.size
            out = directory / "fit.usda"
            fields = dict(stage=stage, layers=[str(p) for p in layers], target=target,
                          target_colorspace=colorspace, out=out)
            summary = self.gl.call("fit", fields, session.colour, progress=self._progress)
            fitted = time.perf_counter() - started
            with self.lock:
                self.fit.update(state="rendering", summary=summary, fit_seconds=round(fitted, 3))
            self.publish("fit", self.fit_json())
            # The after image as the scene image is made: the coarse frame to compare at once (the
            # fit is done then), then the frame at the default tolerance.
            after = (stage, [out, *layers], camera, size, session.colour)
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
        edits = self.session.fit_edits()       # what the page holds now; written on the worker
        with self.lock:
            self.gl.cancel.clear()
            self.images.pop("after", None)
            self.fit = {"state": "queued", "number": number, "evaluations": 0, "objective": None}
        self.worker.submit(self._fit, number, directory, edits)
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
            with self.session.lock:
                return self.session.target_png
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
        """The request's JSON body: 413 past MAX_BODY_BYTES (before more than that is read), 400 for
        what is not JSON or nests deeper than MAX_JSON_DEPTH (parsed off the event loop)."""
        too_big = f"request body: larger than {MAX_BODY_BYTES} bytes"
        length = request.headers.get("content-length")
        if length is not None and not length.isdigit():
            raise _Http(400, f"request body: Content-Length {length[:40]!r} is not a number")
        if length is not None and int(length) > DRAIN_BYTES:
            raise _Http(413, too_big)       # answered at once, the connection closed on the rest
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size <= MAX_BODY_BYTES:
                chunks.append(chunk)
            elif size > DRAIN_BYTES:
                break
            # else: read (and drop) the rest of a body not much too large, so that a client that
            # sends it whole before it reads (urllib, most scripts) gets the 413, not a broken pipe
        if size > MAX_BODY_BYTES:
            raise _Http(413, too_big)
        try:
            return await asyncio.to_thread(load_json, b"".join(chunks) or b"null")
        except JSONError as exc:
            raise _Http(400, f"request body: {exc}") from None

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
            return error(404, f"image {name[:80]!r}: not ready (or no such image: scene, target, before, after)")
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

    async def starlette_error(request: Request, exc: HTTPException):
        # Starlette's own (no such route: 404, a method the route does not take: 405), as JSON too
        return error(exc.status_code, f"{request.method} {request.url.path[:120]}: {exc.detail}")

    async def internal_error(request: Request, exc: Exception):
        # Starlette raises the exception again after this response: Guard takes it, so that the
        # server prints no traceback.
        return internal(exc)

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
                    exception_handlers={_Http: http_error, HTTPException: starlette_error, Exception: internal_error})
    # A path with a slash too many is no route (404), not a redirect to a guess at one (307, which the
    # fuzzer found: DELETE /api/patterns/..%2F).
    app.router.redirect_slashes = False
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

