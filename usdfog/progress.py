"""Progress for long commands: a live line on a terminal (rich, through typer), and in a farm log (no
terminal) a plain line every LOG_EVERY seconds, so that a job's log shows it is alive and how far it
got: what it is doing, the percent done where it is known, the time elapsed and an estimate of the
time left (from the rate so far: for a fit, of its evaluation budget, so an upper bound).

The log's lines come from a heartbeat thread, not from the work's own updates: a phase that makes
no update for a minute (a decomposition, a scene's set-up) still gets its line every LOG_EVERY s,
with the latest state."""

from __future__ import annotations

import sys
import threading
import time

LOG_EVERY = 5.0     # seconds between progress lines in a log


def progress_line(label: str, text: str, elapsed: float, fraction: float | None = None,
                  bound: bool = False) -> str:
    """usdfog: LABEL: TEXT[, P%], E s elapsed[, about L s left]: the one form of a progress line.
    `bound`: the fraction is of a budget the work may stop well short of (the estimate is at most)."""
    line = f"usdfog: {label}: {text}"
    if fraction is not None:
        line += f", {100 * min(max(fraction, 0.0), 1.0):.0f}%"
    line += f", {elapsed:.1f} s elapsed"
    if fraction is not None and 0 < fraction < 1:
        left = elapsed / fraction * (1 - fraction)
        line += f", {'at most' if bound else 'about'} {left:.0f} s left"
    return line


class Progress:
    """`update(text, fraction)` as often as wanted (`fraction`: of the work done, None where not
    known; `bound`: a fraction of a budget); `close()` at the end. Quiet: nothing at all."""

    def __init__(self, label: str, quiet: bool = False, stream=None, every: float | None = None,
                 started: float | None = None):
        every = LOG_EVERY if every is None else every     # read here: a test may set the module's value
        self.label, self.quiet, self.every = label, quiet, every
        self.stream = stream or sys.stderr
        # `started` (time.monotonic()'s): a phase's first start (Phases); no line yet since then.
        self.started = self._last = time.monotonic() if started is None else started
        self._state: tuple[str, float | None, bool] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._live = self._beat = None
        if quiet:
            return
        if self.stream.isatty():
            from rich.console import Console
            from rich.live import Live
            self._live = Live("", console=Console(file=self.stream), transient=True, refresh_per_second=8)
            self._live.start()
        elif every > 0:
            self._beat = threading.Thread(target=self._heartbeat, name=f"usdfog {label} progress", daemon=True)
            self._beat.start()

    def _line(self, now: float) -> str:
        text, fraction, bound = self._state
        return progress_line(self.label, text, now - self.started, fraction, bound)

    def update(self, text: str, fraction: float | None = None, bound: bool = False):
        if self.quiet:
            return
        now = time.monotonic()
        with self._lock:
            self._state = (text, fraction, bound)
            if self._live is not None:
                self._live.update(self._line(now))
            elif now - self._last >= self.every:
                self._print(now)

    def _print(self, now: float):
        print(self._line(now), file=self.stream, flush=True)
        self._last = now

    def _heartbeat(self):
        # Wakes often enough to keep the promised interval whatever the updates do.
        while not self._stop.wait(min(self.every, 0.5)):
            now = time.monotonic()
            with self._lock:
                if self._state is not None and now - self._last >= self.every:
                    self._print(now)

    def close(self):
        self._stop.set()
        if self._beat is not None:
            self._beat.join()
            self._beat = None
        if self._live is not None:
            self._live.stop()
            self._live = None


class Phases:
    """Progress through a command's phases, each its own `Progress` with its own label (a fit, then
    its report, then the fit again for a polish or the next frame): `update(label, text, fraction,
    bound)`; a new label closes the line before it, so that nothing of a phase prints once the next
    has begun. The first phase starts with the Phases (as a Progress made then would: its elapsed
    time includes the set-up before its first update), a later one at its first update; a phase that
    comes back keeps its first start (its elapsed time, and the estimate from its fraction of a
    budget, are of the phase as a whole). `close()` at the end."""

    def __init__(self, quiet: bool = False, stream=None, every: float | None = None):
        self.quiet, self.stream, self.every = quiet, stream, every
        self._begun = time.monotonic()
        self._started: dict[str, float] = {}
        self._current: Progress | None = None

    def update(self, label: str, text: str, fraction: float | None = None, bound: bool = False):
        if self._current is None or self._current.label != label:
            self.close()
            started = self._started.setdefault(label, time.monotonic() if self._started else self._begun)
            self._current = Progress(label, self.quiet, self.stream, self.every, started)
        self._current.update(text, fraction, bound)

    def close(self):
        if self._current is not None:
            self._current.close()
            self._current = None
