"""Where the draw server renders and fits: one GL process, driven by one thread.

usdfog's GL context (`usdfog.gl.default_context`) is one per process and not thread-safe, and a
render on llvmpipe holds the interpreter for its whole dispatch (seconds for a 600x400 frame), which
would freeze the web server's event loop. So every render and fit runs in one child process
(`GLProcess`: `python -m usdfog.draw.worker`, a usdfog.processes.Child), called in order from one
thread (`Worker`); the server's event loop only waits on futures. The child has its own process
group (Ctrl-C reaches the server, which ends it even in the middle of a fit), none of the server's
standard streams, and the kernel kills it when the server dies, however the server went.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import io
import pickle
import queue
import threading
import time

import numpy as np

from .. import processes



class Worker:
    """One thread that runs submitted calls in order."""

    def __init__(self):
        self._jobs: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="usdfog-draw-worker", daemon=True)
        self._thread.start()

    def submit(self, fn, *args, **kwargs) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._jobs.put((future, fn, args, kwargs))
        return future

    def _run(self):
        while True:
            future, fn, args, kwargs = self._jobs.get()
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn(*args, **kwargs))
            except BaseException as exc:  # handed to whoever waits on the future
                future.set_exception(exc)


class GLProcess:
    """The child process that owns the GL context; `call` runs one task there (one at a time).
    `cancel.set()` asks a running fit to stop, `cancel.clear()` takes that back (in order with
    the tasks: a clear before a fit is seen before the fit starts)."""

    def __init__(self):
        self._child = processes.Child(__name__, name="the draw page's GL process")
        self._lock = threading.Lock()
        self.cancel = _Flag(self._child)

    def call(self, task: str, *args, progress=None):
        with self._lock:
            self._send(("task", task, args))
            while True:
                try:
                    kind, payload = self._child.receive(timeout=1.0)
                except TimeoutError:
                    continue
                except processes.ChildGone as exc:
                    raise RuntimeError(f"the GL process ended ({exc})") from None
                if kind == "progress":
                    if progress is not None:
                        progress(*payload)
                elif kind == "ok":
                    return payload
                else:
                    raise payload

    def _send(self, message):
        try:
            self._child.send(message)
        except processes.ChildGone as exc:
            raise RuntimeError(f"the GL process ended ({exc})") from None

    def close(self):
        self._child.end()


class _Flag:
    """GLProcess.cancel: set and clear go to the GL process as messages."""

    def __init__(self, child: processes.Child):
        self._child = child

    def set(self):
        with contextlib.suppress(processes.ChildGone):
            self._child.send(("cancel", True))

    def clear(self):
        with contextlib.suppress(processes.ChildGone):
            self._child.send(("cancel", False))


# -- in the GL process ----------------------------------------------------------------------------------

def _serve():
    # The kernel's death signal, not a thread: a dispatch holds the interpreter for seconds.
    receive, send = processes.adopted(death_signal=True)
    tasks: queue.Queue = queue.Queue()
    cancel = threading.Event()

    def on_message(message):
        if message[0] == "cancel":
            (cancel.set if message[1] else cancel.clear)()
        else:
            tasks.put(message[1:])

    processes.lifeline(receive, on_message)   # the server closed its end (or is gone): end here
    while True:
        task, args = tasks.get()
        try:
            send.send(("ok", _TASKS[task](*args, results=send, cancel=cancel)))
        except BaseException as exc:  # sent back whole when it pickles (usdfog's errors do)
            try:
                pickle.dumps(exc)
            except Exception:
                exc = RuntimeError(f"{type(exc).__name__}: {exc}")
            send.send(("error", exc))


def _render_progressive(stage, layers, camera, size, colour, *, results, cancel) -> bytes | None:
    """The scene image and a fit's after image: the stage (with `layers`) at `size` as
    `render --preview` renders it (Renderer.progressive): the coarse frame goes
    back as progress ("coarse", PNG bytes) as soon as it is made, the frame at the default tolerance
    is returned (None when `cancel` was set in between: the page no longer wants it). The PNGs are
    for `colour` (images.Colour: the server's --ocio-config and --display)."""
    from ..aovs import render_options
    from ..images import display_encode
    from ..render import Renderer
    from ..usd.read import read_scene

    scene = read_scene(stage, layers=layers, camera=camera, colour=colour)
    with Renderer(scene, size[0], size[1], render_options()) as renderer:     # `render`'s default tolerance
        for frame in renderer.progressive(renderer.options.tolerance):
            png = png_bytes(display_encode(frame.image, colour))
            if frame.level == "full":
                return png
            results.send(("progress", (frame.level, png)))
            if cancel.is_set():
                return None
    return None


def _fit(fields, colour, *, results, cancel) -> dict:
    """`usdfog fit` of the job `fields` (job_from_fields' names) in `colour` (images.Colour, the
    server's); progress goes back as it comes, and
    the fit stops when `cancel` is set. Returns the summary as `fit --json` prints it."""
    from ..job import job_from_fields, run_fit

    last = [0.0]

    def progress(step):
        now = time.monotonic()
        if now - last[0] >= 0.05:   # every trial comes here: a message per 50 ms is enough for the page
            last[0] = now
            results.send(("progress", (step.count, step.objective)))
        return False if cancel.is_set() else None

    return run_fit(job_from_fields(fields, colour), progress=progress).to_json()


_TASKS = {"render_progressive": _render_progressive, "fit": _fit}


def png_bytes(display: np.ndarray) -> bytes:
    """(H, W, 3) display-referred RGB in [0, 1] as 8-bit PNG bytes."""
    from PIL import Image

    rgb = np.clip(np.asarray(display, dtype=np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb), "RGB").save(buffer, format="PNG", compress_level=3)
    return buffer.getvalue()


if __name__ == "__main__":
    _serve()
