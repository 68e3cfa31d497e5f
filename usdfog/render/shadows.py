"""The shadow atlas: every emitter's shadow maps in one float32 texture (`ShadowAtlas`, GL), and what
the renderer learns from them, as plain numpy functions over the atlas read back:
- `reaching_fog`: per light, whether anything in its maps is in front of some fog (else frame.glsl's
  in-scatter skips visibility);
- `bounds_pyramid`: scan.glsl's min/max pyramid over the atlas;
- `face_maps`, `occluded_share`: one light's maps, and the solid angle they hold occluders in.

The atlas holds, 6 faces across, a row of 6 cube faces of distance per sphere light, and one map of
depth along the axis per distant light, six to a row (`atlas_cells`); rows from the bottom as GL
has them; FLT_MAX where nothing is in front.
"""

from __future__ import annotations

import math

import moderngl
import numpy as np

from .. import gl
from ..scene import Medium
from .resources import set_uniform

ATLAS_TEXELS = 1 << 25      # the shadow atlas's most texels (128 MiB of float32, and as much depth)
CLEAR = float(np.finfo(np.float32).max)   # an atlas texel with no occluder
# common.glsl's FACE_*: (forward, right, up) of each cube face
FACES = (((1, 0, 0), (0, 0, 1), (0, 1, 0)), ((-1, 0, 0), (0, 0, -1), (0, 1, 0)),
         ((0, 1, 0), (1, 0, 0), (0, 0, -1)), ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
         ((0, 0, 1), (-1, 0, 0), (0, 1, 0)), ((0, 0, -1), (1, 0, 0), (0, 1, 0)))


def atlas_cells(lights) -> list[tuple[int, int]]:
    """Per light, the (row, column) of the shadow atlas its maps start at: a sphere light's six
    faces fill a row, distant lights' single maps share rows six at a time."""
    cells, row, column = [], -1, 6
    for light in lights:
        if light.kind == "sphere":
            row, column = row + 1, 6
            cells.append((row, 0))
        else:
            if column == 6:
                row, column = row + 1, 0
            cells.append((row, column))
            column += 1
    return cells


def face_maps(atlas: np.ndarray, n: int, cell: tuple[int, int], kind: str) -> np.ndarray:
    """One light's maps out of the atlas (rows of n texels, 6n wide) at its `cell`: (faces, n, n),
    6 cube faces for a sphere light (common.glsl's FACE_* order), 1 for a distant one."""
    row, column = cell
    count = 6 if kind == "sphere" else 1
    maps = atlas[row * n:(row + 1) * n, column * n:(column + count) * n]      # (v, face, u)
    return maps.reshape(n, count, n).transpose(1, 0, 2).copy()


def occluded_share(faces: np.ndarray, distance: float) -> float:
    """The share of the sphere around a sphere light (by solid angle) that its cube maps `faces`
    (6, n, n) hold something closer than `distance` in."""
    n = faces.shape[-1]
    s = (np.arange(n) + 0.5) / n * 2.0 - 1.0
    solid = (1.0 + s[:, None] ** 2 + s[None, :] ** 2) ** -1.5          # a cube texel's solid angle, relative
    return float((solid * (faces < distance)).sum() / (6.0 * solid.sum()))


def box_exits(medium: Medium, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Where rays (world, |dirs| = 1) leave the medium's box, or -inf where they miss it."""
    box_from_world = medium.box_from_world
    lo, hi = np.asarray(medium.box_min, np.float64), np.asarray(medium.box_max, np.float64)
    ob = origins @ box_from_world[:3, :3].T + box_from_world[:3, 3]
    db = dirs @ box_from_world[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - ob) / db, (hi - ob) / db
    t0, t1 = np.nan_to_num(t0, nan=-np.inf), np.nan_to_num(t1, nan=np.inf)
    enter, leave = np.minimum(t0, t1).max(axis=1), np.maximum(t0, t1).min(axis=1)
    return np.where((leave > np.maximum(enter, 0.0)), leave, -np.inf)


def reaching_fog(atlas: np.ndarray, n: int, cells, lights, medium: Medium,
                 frames: dict[int, tuple[np.ndarray, float]], radius: float) -> list[bool]:
    """Per light, whether anything in its shadow map lies in front of some fog: a texel whose
    occluder distance is below where the texel's ray from the light leaves the fog box. Where
    none does, no fog is in its shadow and frame.glsl's in-scatter skips visibility (surfaces
    still look it up). `atlas`: (rows * n, 6n) as read back; `cells`: `atlas_cells(lights)`;
    `frames`: the distant lights' `lighttable.distant_frame`s; `radius`: the scene's bounding
    sphere's, for a tolerance."""
    # Blocks of texels: the nearest occluder in the block against the farthest exit of the
    # rays through its corners and centre (the exit distance is smooth across a block; 1% spare).
    block = max(1, n // 32)
    m = -(-n // block)
    edges = np.minimum(np.arange(m + 1) * block, n) / n * 2 - 1        # block edges in s
    corners = [(edges[:-1], edges[:-1]), (edges[1:], edges[:-1]), (edges[:-1], edges[1:]), (edges[1:], edges[1:]),
               ((edges[:-1] + edges[1:]) / 2, (edges[:-1] + edges[1:]) / 2)]
    shadowed = []
    for i, (light, (row, column)) in enumerate(zip(lights, cells)):
        count = 6 if light.kind == "sphere" else 1
        first = column * n
        maps = atlas[row * n:(row + 1) * n, first:first + count * n].reshape(n, count, n)   # (v, face, u); clear: FLT_MAX
        if n % block:
            padded = np.full((m * block, count, m * block), CLEAR, dtype=np.float32)
            padded[:n, :, :n] = maps
            maps = padded
        nearest = maps.reshape(m, block, count, m, block).min(axis=(1, 4)).transpose(1, 0, 2)  # (face, v, u)
        farthest = np.full((count, m, m), -np.inf)
        for su, sv in corners:
            u, v = np.meshgrid(su, sv)                                          # (v block, u block)
            for f in range(count):
                if light.kind == "sphere":
                    fwd, right, up = (np.array(a, dtype=np.float64) for a in FACES[f])
                    dirs = fwd + u.reshape(-1, 1) * right + v.reshape(-1, 1) * up
                    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
                    leave = box_exits(medium, np.broadcast_to(light.position, dirs.shape), dirs)
                else:
                    world_from_light = np.linalg.inv(frames[i][0])
                    uv = np.stack([(u.ravel() + 1) / 2, (v.ravel() + 1) / 2, np.zeros(u.size), np.ones(u.size)], 1)
                    origins = (uv @ world_from_light.T)[:, :3]
                    leave = box_exits(medium, origins, np.broadcast_to(light.axis, origins.shape))
                farthest[f] = np.maximum(farthest[f], leave.reshape(m, m))
        shadowed.append(bool((nearest < farthest * 1.01 + 1e-6 * radius).any()))
    return shadowed


def bounds_pyramid(atlas: np.ndarray, n: int) -> tuple[np.ndarray, int, int]:
    """scan.glsl's `Bounds`: levels m = 0, 1, ... of a pyramid over the whole atlas, where level m
    holds, per block of 2^(m+1) x 2^(m+1) texels, the nearest and the farthest occluder distance
    over the 2 x 2 blocks from it on (a box of texels narrower than a block lies in the 2 x 2
    blocks from its corner's: one lookup; that decided the street's cells as four lookups of
    single blocks did, in 0.8x the time), up to blocks of 2^L >= n texels (a stretch's image
    within one face spans fewer than n texels a side). The atlas is padded to whole blocks of
    the coarsest level with the clear value (FLT_MAX: no occluder), so that every level covers
    all of it. The levels lie side by side in a grid of the padded atlas's width, level m from
    column width - width / 2^m on, stored in tiles of 8 x 8 (2 x 2 neighbours are then mostly one
    cache line: on llvmpipe a lookup that misses the cache costs several that do not). Returns
    the array to upload (float32, contiguous), L and the grid's width."""
    levels = max(1, (n - 1).bit_length())
    unit = max(1 << levels, 16)
    rows, columns = atlas.shape
    big = np.finfo(np.float32).max
    lo = np.full((-(-rows // unit) * unit, -(-columns // unit) * unit), big, np.float32)
    lo[:rows, :columns] = atlas
    hi = lo
    width = lo.shape[1]
    packed = np.zeros((lo.shape[0] // 2, width, 2), np.float32)
    for m in range(levels):
        h, w = lo.shape[0] // 2, lo.shape[1] // 2
        lo = lo.reshape(h, 2, w, 2).min(axis=(1, 3))
        hi = hi.reshape(h, 2, w, 2).max(axis=(1, 3))
        first = width - (width >> m)
        # each block's entry: the 2 x 2 blocks from it on (one lookup for a box's 2 x 2 blocks)
        lo_p = np.pad(lo, ((0, 1), (0, 1)), constant_values=big)
        hi_p = np.pad(hi, ((0, 1), (0, 1)), constant_values=big)
        packed[:h, first:first + w, 0] = np.minimum(np.minimum(lo_p[:-1, :-1], lo_p[1:, :-1]),
                                                    np.minimum(lo_p[:-1, 1:], lo_p[1:, 1:]))
        packed[:h, first:first + w, 1] = np.maximum(np.maximum(hi_p[:-1, :-1], hi_p[1:, :-1]),
                                                    np.maximum(hi_p[:-1, 1:], hi_p[1:, 1:]))
    tiled = packed.reshape(packed.shape[0] // 8, 8, width // 8, 8, 2).transpose(0, 2, 1, 3, 4)
    return np.ascontiguousarray(tiled), levels, width


class ShadowAtlas:
    """The atlas texture and its layout (GL: `render` draws the maps by shaders/shadow.glsl). `shadowed` False: no maps (shadows off or
    no geometry), a dummy texel."""

    def __init__(self, resources, lights, shadow_size: int, shadowed: bool):
        ctx = resources.ctx
        self.cells = atlas_cells(lights)
        self.rows = 1 + max((row for row, _ in self.cells), default=0)
        limit = ctx.info["GL_MAX_TEXTURE_SIZE"]
        # within GL's texture side and ATLAS_TEXELS (a dome's 64 directions take 11 rows)
        self.size = min(shadow_size, limit // max(6, self.rows), math.isqrt(ATLAS_TEXELS // (6 * self.rows)))
        self.shadowed = shadowed
        # the shaders' slot: a sphere light's row, a distant light's 6 row + column; -1 without maps
        self.slots = [(r if l.kind == "sphere" else 6 * r + c) if shadowed else -1
                      for l, (r, c) in zip(lights, self.cells)]
        n = self.size
        size = (6 * n, n * self.rows) if shadowed else (1, 1)
        self.texture = resources.keep(ctx.texture(size, 1, dtype="f4"))
        self.texture.filter = (moderngl.NEAREST, moderngl.NEAREST)

    def render(self, resources, vbo, lights_buffer, lights, centre: np.ndarray, radius: float, near_field: float):
        """Each light's maps (shadow.glsl, the light table bound at 1): a sphere light's six faces of
        distance, a distant light's depth along its axis."""
        if not self.shadowed:
            return
        ctx, n = resources.ctx, self.size
        depth = resources.keep(ctx.depth_renderbuffer(self.texture.size))
        fbo = resources.keep(ctx.framebuffer(color_attachments=[self.texture], depth_attachment=depth))
        fbo.use()
        fbo.clear(CLEAR, 0.0, 0.0, 0.0, depth=1.0)
        prog = resources.keep(gl.program(ctx, "shadow.glsl"))
        vao = resources.keep(ctx.vertex_array(prog, [(vbo, "3f 12x 4x", "in_position")]))
        lights_buffer.bind_to_storage_buffer(1)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        reach = 2.0 * radius
        for i, (light, (row, column)) in enumerate(zip(lights, self.cells)):
            prog["light_index"] = i
            if light.kind == "sphere":
                set_uniform(prog, "near", near_field)
                set_uniform(prog, "far", reach + float(np.linalg.norm(light.position - centre)))
                for face in range(6):
                    prog["face"] = face
                    fbo.viewport = (face * n, row * n, n, n)
                    vao.render(moderngl.TRIANGLES)
            else:
                set_uniform(prog, "near", 0.0)
                set_uniform(prog, "far", 2.0 * reach)
                fbo.viewport = (column * n, row * n, n, n)
                vao.render(moderngl.TRIANGLES)
        ctx.disable(moderngl.DEPTH_TEST)

    def read(self) -> np.ndarray:
        """The atlas as float32 (rows * size, 6 size), read back (not kept: a dome's is 128 MiB)."""
        n = self.size
        return np.frombuffer(self.texture.read(), dtype=np.float32).reshape(n * self.rows, 6 * n)
