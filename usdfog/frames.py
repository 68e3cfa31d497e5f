"""Frame ranges and numbered image sequences, as compositing packages name them.

`--frames 1001-1024`, `1001-1024x2` (every second frame), `1001,1005,1010-1012`; frame F is read
and written at USD time code F. A sequence's file name carries the frame as `#` padding (Nuke and
Houdini: `plate.####.exr` is `plate.1001.exr`, one `#` per digit) or printf's `%04d` (`%d`
unpadded); a longer frame number is written whole.
"""

from __future__ import annotations

import re

_TOKEN = re.compile(r"#+|%(0\d+)?d")
_RANGE = re.compile(r"^(-?\d+)(?:-(-?\d+)(?:x(\d+))?)?$")
MAX_FRAMES = 100_000


def parse(spec: str) -> tuple[int, ...]:
    """The frames a `--frames` value names, in order, each once; ValueError says what is wrong."""
    frames: list[int] = []
    for part in spec.replace(" ", "").split(","):
        match = _RANGE.match(part)
        if not match:
            raise ValueError(f"{part!r} is not a frame, FIRST-LAST or FIRST-LASTxSTEP")
        first, last, step = match.group(1), match.group(2), match.group(3)
        first = int(first)
        last = first if last is None else int(last)
        step = 1 if step is None else int(step)
        if last < first:
            raise ValueError(f"{part!r}: the last frame comes before the first")
        if step < 1:
            raise ValueError(f"{part!r}: the step must be at least 1")
        if len(frames) + (last - first) // step + 1 > MAX_FRAMES:
            raise ValueError(f"more than {MAX_FRAMES} frames")
        frames.extend(range(first, last + 1, step))
    seen: set[int] = set()
    return tuple(f for f in frames if not (f in seen or seen.add(f)))


def numbered(name: str) -> bool:
    """Whether a file name carries a frame number token."""
    return _TOKEN.search(name) is not None


def path_for(name: str, frame: int) -> str:
    """`name` with every frame token replaced by `frame`."""
    def one(match: re.Match) -> str:
        token = match.group(0)
        width = len(token) if token.startswith("#") else int(match.group(1) or "0")
        return f"{frame:0{width}d}" if frame >= 0 else f"-{-frame:0{width}d}"
    return _TOKEN.sub(one, name)
