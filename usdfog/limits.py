"""The limits on everything that sizes usdfog's memory or time, in one place: the CLI, the draw
server, the stage reader and the batch manifest reader all check these (README, "Limits"; the
schema's docs state the pattern limits).

| limit                | value   | what it bounds |
|----------------------|---------|----------------|
| MAX_RINGS            | 64      | a glow pattern's circles (`usdfog:pattern:rings`, `--rings`) |
| MAX_SAMPLES          | 1024    | a pattern's samples per circle or along its line (`usdfog:pattern:samples`, `--samples`) |
| MAX_PATTERN_POINTS   | 4096    | one pattern's sample points (a glow's rings x samples) |
| MAX_PATTERNS         | 256     | the control patterns of one stage |
| MAX_POINTS           | 16384   | the sample points of all of a stage's patterns together |
| MAX_FRAMES           | 100000  | the frames of one sequence (`--frames`, a manifest's `frames`) |
| MAX_PADDING          | 32      | the digits of a frame token (`####`, `%04d`) in a target's name |
| MAX_SHOTS            | 100000  | the shots of one batch manifest |
| MAX_MANIFEST_BYTES   | 64 MiB  | a batch manifest file |
| MAX_WORKERS          | 256     | `batch --workers` (a LocalCluster's processes on this machine) |
| MAX_EMITTER_SAMPLES  | 1024    | `render --area-samples` and `--dome-samples` (a shadow map each, per light) |
| MAX_BODY_BYTES       | 1 MiB   | a draw server request's body (HTTP 413 above it) |
| MAX_JSON_DEPTH       | 32      | nesting of a JSON value (a draw request body, a manifest line) |
| CONNECT_TIMEOUT      | 30 s    | `batch --scheduler`: connecting and Dask's handshake, whatever answers |
| WORKER_TIMEOUT       | 300 s   | `batch --scheduler`: the wait for the cluster's first worker (`--worker-timeout`) |

A sample point costs the fit its filter's taps (up to 324 pixels each: an 8th-order binomial
around a bilinear sample), so MAX_POINTS keeps a fit's samplers to about 170 MB at the widest
filter; the pattern limits are well above what a hand-drawn pattern needs (the schema's fallbacks
are 4 rings of 16 samples).

Checks that more than one front-end applies are functions here returning a message (None when the
value is within its limit), which each front-end words as its own error: the CLI and the draw page
with the option's name, the reader with the attribute's.
"""

from __future__ import annotations

import json
import math

MAX_RINGS = 64
MAX_SAMPLES = 1024
MAX_PATTERN_POINTS = 4096
MAX_PATTERNS = 256
MAX_POINTS = 16384
MAX_FRAMES = 100_000
MAX_PADDING = 32
MAX_SHOTS = 100_000
MAX_MANIFEST_BYTES = 64 << 20
MAX_WORKERS = 256
MAX_EMITTER_SAMPLES = 1024
MAX_BODY_BYTES = 1 << 20
MAX_JSON_DEPTH = 32
CONNECT_TIMEOUT = 30.0
# A farm's workers may join after its scheduler started (a queue's slots), but a scheduler without
# any would hold a batch's shots for good.
WORKER_TIMEOUT = 300.0


def pattern_points(kind: str, rings: int, samples: int) -> int:
    """The sample points a pattern makes (patterns.sample_points): rings x samples for a glow, else
    samples."""
    return rings * samples if kind == "glow" else samples


def pattern_size(kind: str, rings: int, samples: int) -> str | None:
    """What is wrong with a pattern's rings and samples against the limits, else None. (Each one
    alone is also checked where it is given: `--rings` and `--samples` by their ranges.)"""
    if rings > MAX_RINGS:
        return f"{rings} rings: at most {MAX_RINGS}"
    if samples > MAX_SAMPLES:
        return f"{samples} samples: at most {MAX_SAMPLES}"
    points = pattern_points(kind, rings, samples)
    if points > MAX_PATTERN_POINTS:
        return f"{rings} rings of {samples} samples make {points} sample points: at most {MAX_PATTERN_POINTS}"
    return None


def stage_size(patterns: int, points: int) -> str | None:
    """What is wrong with a stage's count of patterns and their sample points in all, else None."""
    if patterns > MAX_PATTERNS:
        return f"{patterns} control patterns: at most {MAX_PATTERNS}"
    if points > MAX_POINTS:
        return f"its patterns make {points} sample points in all: at most {MAX_POINTS}"
    return None


class JSONError(ValueError):
    """A JSON text that is not JSON, or beyond the limits; the message says which."""


def _constant(name: str):
    raise JSONError(f"{name} is not JSON (a number must be finite)")


def depth(value) -> int:
    """How deeply a parsed JSON value nests (a scalar 0, [] or {} 1), without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, level = stack.pop()
        if isinstance(item, (list, dict)):
            deepest = max(deepest, level)
            if level > MAX_JSON_DEPTH:
                return level
            stack.extend((v, level + 1) for v in (item.values() if isinstance(item, dict) else item))
    return deepest


def load_json(text: str | bytes):
    """A JSON value, strictly: NaN and Infinity refused (they are not JSON), and nesting deeper than
    MAX_JSON_DEPTH refused (Python's parser recurses: a deep enough text is a RecursionError, and
    what handles the value afterwards recurses too). JSONError says what is wrong."""
    try:
        if isinstance(text, (bytes, bytearray)):
            text = bytes(text).decode("utf-8")      # JSON is UTF-8 (RFC 8259), whatever BOM it starts with
        value = json.loads(text, parse_constant=_constant)
    except RecursionError:
        raise JSONError(f"nested deeper than {MAX_JSON_DEPTH} levels") from None
    except UnicodeDecodeError as exc:
        raise JSONError(f"not UTF-8 text (byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise JSONError(f"not JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    if depth(value) > MAX_JSON_DEPTH:
        raise JSONError(f"nested deeper than {MAX_JSON_DEPTH} levels")
    return value


def finite_number(value) -> bool:
    """A JSON number usdfog can take: an int or a finite float (never a bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
