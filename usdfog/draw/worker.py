"""Where the draw server renders and fits: one GL process, driven by one thread.

usdfog's GL context (`usdfog.gl.default_context`) is one per process and not thread-safe, and a
render on llvmpipe holds the interpreter for its whole dispatch (seconds for a 600x400 frame), which
would freeze the web server's event loop. So every render and fit runs in one child process
(`GLProcess`, spawned once, a daemon: Ctrl-C ends it even in the middle of a fit), called in order
from one thread (`Worker`); the server's event loop only waits on futures.
"""

from __future__ import annotations

import concurrent.futures
import io
import multiprocessing
import pickle
import queue
import signal
import threading

import numpy as np

from ..render import RenderOptions

PREVIEW = RenderOptions(steps=16)      # the first, quick scene image (rendered at half size)
FINE = RenderOptions(steps=64)         # the finer one, and before and after a fit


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
    """The child process that owns the GL context; `call` runs one task there (one at a time)."""

    def __init__(self):
        context = multiprocessing.get_context("spawn")
        self._tasks, self._results = context.Queue(), context.Queue()
        self.cancel = context.Event()
        self._process = context.Process(target=_serve, args=(self._tasks, self._results, self.cancel),
                                        name="usdfog-draw-gl", daemon=True)
        self._process.start()
        self._lock = threading.Lock()

    def call(self, task: str, *args, progress=None):
        with self._lock:
            self._tasks.put((task, args))
            while True:
                try:
                    kind, payload = self._results.get(timeout=1.0)
                except queue.Empty:
                    if not self._process.is_alive():
                        raise RuntimeError(f"the GL process ended (exit code {self._process.exitcode})") from None
                    continue
                if kind == "progress":
                    if progress is not None:
                        progress(*payload)
                elif kind == "ok":
                    return payload
                else:
                    raise payload

    def close(self):
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(5)


# -- in the GL process ----------------------------------------------------------------------------------

def _serve(tasks, results, cancel):
    # Ctrl-C reaches the whole process group: the server stops this process itself (terminate).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        task, args = tasks.get()
        try:
            results.put(("ok", _TASKS[task](*args, results=results, cancel=cancel)))
        except BaseException as exc:  # sent back whole when it pickles (usdfog's errors do)
            try:
                pickle.dumps(exc)
            except Exception:
                exc = RuntimeError(f"{type(exc).__name__}: {exc}")
            results.put(("error", exc))


def _render(stage, layers, camera, size, steps, scale, *, results, cancel) -> bytes:
    """The stage (with `layers`) rendered at `size` times `scale`, display-encoded, as PNG bytes."""
    from ..images import display_encode
    from ..render import Renderer
    from ..usd.read import read_scene

    scene = read_scene(stage, layers=layers, camera=camera)
    width, height = max(1, round(size[0] * scale)), max(1, round(size[1] * scale))
    with Renderer(scene, width, height, RenderOptions(steps=steps)) as renderer:
        linear = renderer.render()
    return png_bytes(display_encode(linear))


def _fit(fields, *, results, cancel) -> dict:
    """`usdfog fit` of the job `fields` (job_from_fields' names); progress goes back as it comes, and
    the fit stops when `cancel` is set. Returns the summary as `fit --json` prints it."""
    from ..job import job_from_fields, run_fit

    def progress(n, objective):
        results.put(("progress", (int(n), float(objective))))
        return False if cancel.is_set() else None

    cancel.clear()
    return run_fit(job_from_fields(fields), progress=progress).to_json()


_TASKS = {"render": _render, "fit": _fit}


def png_bytes(display: np.ndarray) -> bytes:
    """(H, W, 3) display-referred RGB in [0, 1] as 8-bit PNG bytes."""
    from PIL import Image

    rgb = np.clip(np.asarray(display, dtype=np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb), "RGB").save(buffer, format="PNG", compress_level=3)
    return buffer.getvalue()
