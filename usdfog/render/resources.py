"""The renderer's GL resources: what it keeps (and releases together), the compute programs it
builds once per set of defines, and the one dispatcher every pixel pass goes through (the fixed
march, the decomposition, frame.glsl's batches, the indirect light): the pixels' bounds, GL's
work-group limit, and the pixel and output buffers reused from one dispatch to the next.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Iterable, Iterator

import numpy as np

from .. import gl
from ..errors import RenderError

GROUP = 64                  # local_size_x of the compute passes (march.glsl, frame.glsl, ...)
MAX_GROUPS = 65535          # GL's guaranteed work-group count per dispatch
MOST_PIXELS = MAX_GROUPS * GROUP   # pixels one dispatch runs


def set_uniform(prog, name, value):
    """Set a uniform the compiler kept; GLSL drops the ones a program never reads."""
    if name not in prog:
        return
    if isinstance(value, bytes):
        prog[name].write(value)
    else:
        prog[name].value = value


class Releasing:
    """What holds GL objects (the Renderer, the fit's Evaluator): a `with` block ends in `release()`."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


class Resources:
    """The GL objects of one renderer, released together (`release`), and its compute programs,
    one per shader file and defines (`compute`)."""

    def __init__(self, ctx):
        self.ctx = ctx
        self._kept: list = []
        self._programs: dict = {}

    def keep(self, resource):
        self._kept.append(resource)
        return resource

    def drop(self, resource) -> None:
        """Release one kept resource now (one about to be replaced by a larger one); None: nothing."""
        if resource is not None:
            self._kept.remove(resource)
            resource.release()

    def compute(self, name: str, defines: dict[str, int] | None = None):
        """shaders/`name` as a compute program with `defines`, built on first use (a program is its defines)."""
        key = (name, tuple(sorted((defines or {}).items())))
        if key not in self._programs:
            self._programs[key] = self.keep(gl.compute(self.ctx, name, defines or None))
        return self._programs[key]

    def release(self):
        for resource in reversed(self._kept):
            resource.release()
        self._kept.clear()
        self._programs.clear()


@dataclasses.dataclass(frozen=True)
class Batch:
    """One dispatch of a pass: `program` with `uniforms` over emitters begin..end of the light
    table, writing `floats` float32 per pixel."""

    program: object
    begin: int
    end: int
    floats: int
    uniforms: dict = dataclasses.field(default_factory=dict)


class Dispatcher:
    """Runs passes over pixels. Owns the pixel and output buffers (grown when a dispatch needs more,
    the pixels written only when they change: a fit's trials read the same pixels every time) and
    scan.glsl's scratch buffers; `bind` binds what every pass reads besides them (the light
    table, materials, G-buffer, atlas, grid) at common.glsl's bindings."""

    def __init__(self, resources: Resources, width: int, height: int, lights_buffer, bind: Callable[[], None]):
        self.resources, self.width, self.height = resources, width, height
        self.lights_buffer, self._bind = lights_buffer, bind
        self.pixel_buffer = self.out_buffer = None
        self.pixels = np.zeros((0, 2), dtype=np.int32)     # what the pixel buffer holds
        self.scratch = [None, None]   # scan.glsl's scratch buffers: edges, undecided cells
        self.overflows = None         # and its count of rays per light that dropped edges

    def checked(self, pixels) -> np.ndarray:
        """`pixels` as (N, 2) int32 (x, y), each inside the image (ValueError if not)."""
        pixels = np.ascontiguousarray(pixels, dtype=np.int32).reshape(-1, 2)
        if len(pixels) and (pixels.min() < 0 or (pixels[:, 0] >= self.width).any()
                            or (pixels[:, 1] >= self.height).any()):
            raise ValueError("pixel outside the image")
        return pixels

    def run(self, pixels: np.ndarray, batches: Iterable[Batch], table: np.ndarray | None,
            bind: Callable[[], None] | None = None) -> Iterator[tuple[Batch, Callable[[], np.ndarray]]]:
        """Run `batches` one after another at `pixels` (`checked`, at least one), with the light
        table `table` uploaded first (None: the one there stays) and `bind` binding what a pass
        adds (frame.glsl's bounds and scratch, indirect.glsl's fields). Yields each batch as it
        ran and a function that reads its output, (N, batch.floats) float32: a pass that writes
        per-light records reads once after the last batch, one that sums its batches after each."""
        batches = list(batches)
        count = len(pixels)
        groups = -(-count // GROUP)
        if groups > MAX_GROUPS:
            raise RenderError(f"{count} pixels exceed one dispatch ({MOST_PIXELS}); render in tiles")
        if self._ensure(count, max(b.floats for b in batches)) or not np.array_equal(pixels, self.pixels):
            self.pixel_buffer.write(pixels.tobytes())
            self.pixels = pixels.copy()
        if table is not None:
            self.lights_buffer.write(table.tobytes())
        self.pixel_buffer.bind_to_storage_buffer(0)
        self.out_buffer.bind_to_storage_buffer(3)
        self._bind()
        if bind is not None:
            bind()
        for batch in batches:
            for name, value in batch.uniforms.items():
                set_uniform(batch.program, name, value)
            set_uniform(batch.program, "pixel_count", count)
            set_uniform(batch.program, "light_begin", batch.begin)
            set_uniform(batch.program, "light_end", batch.end)
            batch.program.run(groups)
            size = count * batch.floats
            yield batch, lambda size=size, floats=batch.floats: np.frombuffer(
                self.out_buffer.read(size=size * 4), dtype=np.float32).reshape(count, floats)

    def bind_scratch(self, count: int, per_pixel: tuple[int, int]):
        """scan.glsl's scratch buffers, bound at 5 and 6: `per_pixel` bytes of each per pixel of a
        dispatch (the edges, and the undecided cells of a coarse group)."""
        for k, each in enumerate(per_pixel):
            size = max(1, count) * each
            if self.scratch[k] is None or self.scratch[k].size < size:
                self.resources.drop(self.scratch[k])
                self.scratch[k] = self.resources.keep(self.resources.ctx.buffer(reserve=size))
            self.scratch[k].bind_to_storage_buffer(5 + k)

    def bind_overflows(self, lights: int):
        """scan.glsl's `Overflows`, bound at 7: a count per light of the table, zeroed."""
        size = 4 * max(1, lights)
        if self.overflows is None or self.overflows.size < size:
            self.resources.drop(self.overflows)
            self.overflows = self.resources.keep(self.resources.ctx.buffer(reserve=size))
        self.overflows.write(np.zeros(max(1, lights), np.uint32).tobytes())
        self.overflows.bind_to_storage_buffer(7)

    def read_overflows(self, lights: int) -> np.ndarray:
        """What scan.glsl counted in `Overflows` since bind_overflows: (lights,) rays per light."""
        return np.frombuffer(self.overflows.read(4 * lights), np.uint32).astype(np.int64)

    def _ensure(self, count: int, floats_per_pixel: int) -> bool:
        """Grow the pixel and output buffers when a dispatch needs more (they are reused); True when
        the pixel buffer is new."""
        ctx = self.resources.ctx
        new = self.pixel_buffer is None or self.pixel_buffer.size < count * 8
        if new:
            self.resources.drop(self.pixel_buffer)
            self.pixel_buffer = self.resources.keep(ctx.buffer(reserve=count * 8))
        size = count * floats_per_pixel * 4
        if self.out_buffer is None or self.out_buffer.size < size:
            self.resources.drop(self.out_buffer)
            self.out_buffer = self.resources.keep(ctx.buffer(reserve=size))
        return new
