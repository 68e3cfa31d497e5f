"""A batch's results: the results file, streamed a line per shot, and the tally that sums them up.

The results file is appended to, never replaced: each shot's line goes out in one write() and is
flushed to disk as the shot finishes, so a batch that is killed keeps every line it finished (a
rerun with --resume appends after them). It is not written atomically, by design: what matters is
that no finished line is lost. A batch holds `.<name>.usdfog-lock` beside it while it writes, so two
batches never interleave their lines in one file; a second one is refused at once.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time

import filelock

from ..errors import OutputError
from ..outputs import edit_lock


class ResultsFile:
    """`--results FILE`: JSON lines appended and synced one by one, under the file's lock. `wait`:
    seconds to wait for the lock (0: refuse at once, as a batch does; a per-shot task that appends one
    line waits for the others' single lines)."""

    def __init__(self, path, wait: float = 0):
        self.path, self.wait = pathlib.Path(path), wait
        self._lock = edit_lock(self.path)
        self._fd = None

    def __enter__(self) -> "ResultsFile":
        if os.path.lexists(self.path) and not os.path.isfile(self.path) and not os.path.isdir(self.path):
            # a FIFO would take the lines and keep none of them; a device is no file either
            raise OutputError(f"--results {self.path}: is not a regular file")
        if _foreign(self.path):
            # Lines appended to a file a batch did not write (an image, a text of the user's) would
            # change it, and even the first line's repair below would: refused before anything.
            raise OutputError(f"--results {self.path}: not a results file (it does not start with a JSON line); "
                              "give a new file or one a batch wrote")
        try:
            self._lock.acquire(timeout=self.wait)
        except filelock.Timeout:
            raise OutputError(f"--results {self.path}: another usdfog batch is writing it") from None
        except OSError as exc:
            raise OutputError(f"--results {self.path}: cannot lock it ({exc.strerror})") from None
        try:
            self._fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
            # A line cut short (a machine that went down mid-write) is ended before the next is added.
            size = os.fstat(self._fd).st_size
            if size and os.pread(self._fd, 1, size - 1) != b"\n":
                os.write(self._fd, b"\n")
        except IsADirectoryError:
            self._lock.release()
            raise OutputError(f"--results {self.path}: is a directory") from None
        except OSError as exc:
            self._lock.release()
            raise OutputError(f"--results {self.path}: cannot write ({exc.strerror})") from None
        return self

    def write(self, result: dict):
        data = (json.dumps(result) + "\n").encode()
        while data:          # one write() for any line a regular file takes whole
            data = data[os.write(self._fd, data):]
        os.fsync(self._fd)

    def __exit__(self, *exc):
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        self._lock.release()


@dataclasses.dataclass
class Tally:
    """What the batch did so far: the progress line and the summary at the end."""

    shots: int
    done: int = 0              # fitted and written (or skipped by --resume: done before)
    overridden: int = 0        # fitted and written, but the --into shot's own opinions win over fitted values
    failed: int = 0            # with an "error" and its exit code (--strict: an overridden shot too)
    not_converged: int = 0     # a status other than "converged", written or (--require-converged) not
    skipped: int = 0           # --resume: done before, from the same inputs
    started: float = dataclasses.field(default_factory=time.monotonic)
    ready: float | None = None   # when the cluster took the first shot: the rate counts from here

    def add(self, result: dict):
        if "error" in result:
            self.failed += 1
        elif result.get("overridden"):
            self.overridden += 1
        else:
            self.done += 1
        self.skipped += "skipped" in result
        self.not_converged += result.get("status") not in (None, "converged")

    @property
    def finished(self) -> int:
        return self.done + self.overridden + self.failed

    @property
    def rate(self) -> float:
        """Shots fitted (or failed) per minute since the cluster was ready; skipped ones are free."""
        minutes = (time.monotonic() - (self.ready or self.started)) / 60
        return (self.finished - self.skipped) / minutes if minutes > 0 else 0.0

    def progress(self, dashboard: str | None, width: int = 24) -> str:
        filled = round(width * self.finished / self.shots)
        bar = "#" * filled + "-" * (width - filled)       # no brackets: rich would read them as markup
        where = f", dashboard {dashboard}" if dashboard else ""
        return f"{bar} {self.finished}/{self.shots} shots, {self.failed} failed, {self.rate:.1f} shots/min{where}"

    def to_json(self) -> dict:
        return {"shots": self.shots, "done": self.done, "overridden": self.overridden, "failed": self.failed,
                "notConverged": self.not_converged,
                "skipped": self.skipped, "seconds": round(time.monotonic() - self.started, 3),
                "shotsPerMinute": round(self.rate, 3)}

    def text(self) -> str:
        s = self.to_json()
        return (f"{s['shots']} shots: {s['done']} done ({s['notConverged']} not converged, {s['skipped']} skipped), "
                f"{s['overridden']} overridden by the shot, {s['failed']} failed, {s['seconds']:.1f} s, "
                f"{s['shotsPerMinute']:.1f} shots/min")


def _foreign(path: pathlib.Path) -> bool:
    """Whether `path` is a file that is not empty and whose first byte is not a JSON line's `{`:
    every line a ResultsFile writes is a JSON object, and a line cut short starts as one too."""
    try:
        with open(path, "rb") as f:
            first = f.read(1)
    except OSError:            # missing, a directory: said where it is opened
        return False
    return first not in (b"", b"{")
