"""`usdfog draw`: draw the control patterns on the scene image and the target in a browser, see the
samples the fit reads, save them, fit and compare.

`serve` is the whole command: it reads the stage, listens on 127.0.0.1, prints the page's URL (with
its token, for scripts) as the first line on stdout, opens the browser (with a one-time code, never
the token: app.py) and serves until Ctrl-C. The server is in
`app.py`, what the page holds and how Save writes it in `session.py`, the GL thread in `worker.py`,
the page in `static/` (plain HTML, CSS and JavaScript modules).
"""

from __future__ import annotations

import pathlib
import secrets
import socket
import subprocess
import sys
import threading

from ..errors import UsdFogError


class PortError(UsdFogError, exit_code=2):
    """The port cannot be listened on (in use, or not allowed)."""


def listen(port: int) -> socket.socket:
    """A socket listening on 127.0.0.1:`port` (0: a free port)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", port))
        sock.listen(64)
    except OSError as exc:
        sock.close()
        raise PortError(f"--port {port}: cannot listen on 127.0.0.1:{port} ({exc.strerror})") from None
    sock.set_inheritable(True)
    return sock


def browse(url: str) -> None:
    """Open `url` in the user's browser. The URL is on the command lines of the helper and the
    browser, which every local user can read (/proc/PID/cmdline): it must hold no secret (serve
    gives a file that only this user can read). The browser is the user's and outlives the server,
    so it must hold none of our standard streams (a caller waiting for our output to end would wait
    for the browser): Python's webbrowser runs in a helper process whose streams are /dev/null, in a
    session of its own, and the browser it starts inherits those. The helper is reaped here."""
    helper = subprocess.Popen([sys.executable, "-c", "import sys, webbrowser; webbrowser.open(sys.argv[1])", url],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    threading.Thread(target=helper.wait, daemon=True, name="usdfog: browser helper").start()


def serve(stage: pathlib.Path, *, target: pathlib.Path | None = None, layer: pathlib.Path | None = None,
          camera: str | None = None, port: int = 0, open_browser: bool = True, ready=None, colour=None) -> int:
    """Serve the draw page for `stage` until interrupted; returns the exit status (0).

    target: the target image (default: the stage's usdfog:fit:target; Save then stores it).
    layer: the layer Save writes (created when missing) instead of the stage's root layer; it is
    composed over the stage, as `pattern list --layer` does. camera: the camera prim (default: the
    settings' camera, else the stage's only one). port: 0 picks a free one. `ready(url)` is called
    once the server accepts requests (after the URL is printed). colour: the images.Colour the page
    shows and fits in (`usdfog --ocio-config ... --display ... draw`; None: the default); it goes
    with every task to the page's GL process.
    Errors reading the stage or the target are raised (usdfog.errors) before anything listens."""
    import uvicorn

    from .app import DrawServer, build_app
    from .session import Session

    session = Session(stage, target=target, layer=layer, camera=camera, colour=colour)
    sock = listen(port)
    server = DrawServer(session, secrets.token_urlsafe(24), sock.getsockname()[1])

    def on_ready():
        print(server.url, flush=True)
        print(f"usdfog: drawing on {stage} (Save writes {session.writes}); Ctrl-C to stop", file=sys.stderr,
              flush=True)
        if open_browser:
            browse(server.browser_page().as_uri())
        if ready is not None:
            ready(server.url)

    server.on_ready = on_ready
    # uvicorn's own lines (a request it cannot parse) are not usdfog's to print; the app answers
    # every error it meets itself (app.Guard).
    config = uvicorn.Config(build_app(server), log_level="critical", access_log=False, lifespan="on",
                            timeout_graceful_shutdown=2, h11_max_incomplete_event_size=64 * 1024)
    try:
        uvicorn.Server(config).run(sockets=[sock])
    except KeyboardInterrupt as exc:   # Ctrl-C is how a server stops (uvicorn re-raises it once shut down)
        if type(exc) is not KeyboardInterrupt:
            raise
    finally:
        sock.close()
        server.close()
    return 0


__all__ = ["serve", "PortError"]
