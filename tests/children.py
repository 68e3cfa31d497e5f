"""What the tests and the benchmarks run beside usdfog: a draw server's end (its GL process stopped,
Ctrl-C as a user ends it, SIGKILL where that fails), a layer's write killed midway, a TCP server
that is not Dask. One of each for all; the benchmarks import this with tests/ on sys.path, as they
import conftest and fitting."""

from __future__ import annotations

import contextlib
import pathlib
import signal
import socket
import subprocess
import sys
import threading
import time

import psutil


def interrupt(proc: subprocess.Popen, timeout: float, stopped: psutil.Process | None = None) -> int:
    """Ctrl-C (SIGINT), as a user stops it, then SIGKILL if it has not exited `timeout` s later; its
    exit status. `stopped`: a process of its own that the caller stopped (SIGSTOP), continued first so
    that it can end."""
    if stopped is not None:
        with contextlib.suppress(psutil.Error):
            stopped.send_signal(signal.SIGCONT)
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def stop_the_gl_process(proc: subprocess.Popen, timeout: float = 60.0) -> psutil.Process | None:
    """SIGSTOP the GL process of the draw server `proc` as soon as it has started Python (before it can
    render anything): it stands for a machine so loaded that the first render takes minutes. None
    where none started within `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            children = psutil.Process(proc.pid).children(recursive=True)
        except psutil.Error:
            children = []
        for child in children:
            try:
                if "usdfog.draw.worker" in child.cmdline():
                    child.send_signal(signal.SIGSTOP)
                    return child
            except psutil.Error:
                pass
        time.sleep(0.005)
    return None


# A child that exports a large layer to usdfog's temporary sibling of argv[1] (the name printed
# first): long enough a write to be killed midway, while USD's own temporary file stands beside it.
_EXPORTER = """
import pathlib, sys
from pxr import Sdf
from usdfog.outputs import temporary_sibling
layer = Sdf.Layer.CreateAnonymous(".usda")
for i in range(300000):
    Sdf.PrimSpec(layer, f"p{i}", Sdf.SpecifierDef, "Xform")
tmp = temporary_sibling(pathlib.Path(sys.argv[1]))
print(tmp, flush=True)
layer.Export(str(tmp))
"""


def kill_mid_write(out: pathlib.Path, env: dict | None = None, timeout: float = 120.0) -> tuple[str, bool]:
    """SIGKILL a write of the layer `out` (through usdfog's temporary sibling) while USD writes it:
    the sibling's name, and whether USD's own temporary file was there when the writer was killed
    (False: the writer ended, or `timeout` s passed, before USD made one)."""
    writer = subprocess.Popen([sys.executable, "-c", _EXPORTER, str(out)], env=env, stdout=subprocess.PIPE, text=True)
    try:
        ours = pathlib.Path(writer.stdout.readline().strip()).name
        deadline = time.monotonic() + timeout
        while not (seen := [p for p in out.parent.iterdir() if p.name != ours]):     # USD's file, mid-write
            if writer.poll() is not None or time.monotonic() > deadline:
                break
            time.sleep(0.001)
    finally:
        writer.kill()
        writer.wait()
    return ours, bool(seen)


class Answering:
    """A TCP server on 127.0.0.1 that is not Dask: `reply(connection)` for each connection."""

    def __init__(self, reply):
        self.socket = socket.create_server(("127.0.0.1", 0))
        self.address = f"tcp://127.0.0.1:{self.socket.getsockname()[1]}"
        self.connections, self.reply = [], reply
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                connection, _ = self.socket.accept()
            except OSError:
                return
            self.connections.append(connection)
            threading.Thread(target=self._one, args=(connection,), daemon=True).start()

    def _one(self, connection):
        with contextlib.suppress(OSError):
            self.reply(connection)

    def close(self):
        self.socket.close()
        for connection in self.connections:
            connection.close()
