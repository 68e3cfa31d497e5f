"""Frame ranges and numbered image sequences, as compositing packages name them.

`--frames 1001-1024`, `1001-1024x2` (every second frame), `1001,1005,1010-1012`; frame F is read
and written at USD time code F. A sequence's file name carries the frame as `#` padding (Nuke and
Houdini: `plate.####.exr` is `plate.1001.exr`, one `#` per digit) or printf's `%04d` (`%d`
unpadded); a longer frame number is written whole.
"""

from __future__ import annotations

import re

from .limits import MAX_FRAMES, MAX_PADDING

# The one time rule: the time code every command reads a stage at when --time is not given
# (usd/read.py read_time applies it; every --help states it from here). A shot that authors a
# frame range is meant to be seen at its frames, and its Default opinions may be only fallbacks.
TIME_RULE = ("the stage's startTimeCode where it authors a time range (startTimeCode and endTimeCode), "
             "else the Default time")

_TOKEN = re.compile(r"#+|%(0\d+)?d")
_RANGE = re.compile(r"^(-?\d+)(?:-(-?\d+)(?:x(\d+))?)?$")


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


def _width(match: re.Match) -> int:
    token = match.group(0)
    if token.startswith("#"):
        return len(token)
    digits = (match.group(1) or "0").lstrip("0") or "0"
    return int(digits) if len(digits) <= 9 else 10 ** 9     # int() refuses thousands of digits


def padding_problem(name: str) -> str | None:
    """What is wrong with the name's frame tokens, else None: a width above MAX_PADDING digits
    (`%0999999999d` would make every name a gigabyte)."""
    widest = max((_width(m) for m in _TOKEN.finditer(name)), default=0)
    if widest > MAX_PADDING:
        return f"a frame number padded to {widest} digits: at most {MAX_PADDING}"
    return None


def path_for(name: str, frame: int) -> str:
    """`name` with every frame token replaced by `frame` (its width checked: padding_problem)."""
    problem = padding_problem(name)
    if problem:
        raise ValueError(problem)

    def one(match: re.Match) -> str:
        width = _width(match)
        return f"{frame:0{width}d}" if frame >= 0 else f"-{-frame:0{width}d}"
    return _TOKEN.sub(one, name)
