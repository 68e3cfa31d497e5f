"""Progress for long commands: a live line on a terminal (rich, through typer), and in a farm log (no
terminal) a plain line every few seconds, so that a job's log shows it is alive and how far it got."""

from __future__ import annotations

import sys
import time

LOG_EVERY = 5.0     # seconds between progress lines in a log


class Progress:
    """`update(text)` as often as wanted; `close()` at the end. Quiet: nothing at all."""

    def __init__(self, label: str, quiet: bool = False, stream=None, every: float = LOG_EVERY):
        self.label, self.quiet, self.every = label, quiet, every
        self.stream = stream or sys.stderr
        self.started = self._last = time.monotonic()
        self._live = None
        if not quiet and self.stream.isatty():
            from rich.console import Console
            from rich.live import Live
            self._live = Live("", console=Console(file=self.stream), transient=True, refresh_per_second=8)
            self._live.start()

    def update(self, text: str):
        if self.quiet:
            return
        now = time.monotonic()
        line = f"usdfog: {self.label}: {text}, {now - self.started:.1f} s"
        if self._live is not None:
            self._live.update(line)
        elif now - self._last >= self.every:
            print(line, file=self.stream, flush=True)
            self._last = now

    def close(self):
        if self._live is not None:
            self._live.stop()
            self._live = None
