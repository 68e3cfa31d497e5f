"""The light table the shaders read: one std430 `Light` of shaders/common.glsl per emitter, and the
frames of the distant lights' shadow maps that it carries. No GL here: `light_table` returns the
array the Renderer uploads; tests/test_render_parts.py ties `FIELDS` to common.glsl's struct.
"""

from __future__ import annotations

import math

import numpy as np

from ..scene import Light
from .quadrature import KINDS

# common.glsl's `struct Light`, member by member: (name, first float, floats). std430 lays vec4s and
# a mat4 out without padding, 16 bytes aligned, so the table is a float32 array of LIGHT_FLOATS a row.
FIELDS = (("position_kind", 0, 4), ("axis_radius", 4, 4), ("intensity_slot", 8, 4), ("shaping", 12, 4),
          ("focus_tint", 16, 4), ("lobe", 20, 4), ("light_from_world", 24, 16))
LIGHT_FLOATS = 40           # std430 size of `Light` in common.glsl, in floats
LOBE_CELL, LOBE_DOME = 1.0, 2.0   # common.glsl's Light.lobe.w: an area light's cell, a dome's direction


def orthonormal_frame(forward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([0.0, 1.0, 0.0]) if abs(forward[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    right = np.cross(forward, helper)
    right /= np.linalg.norm(right)
    return right, np.cross(right, forward)


def distant_frame(light: Light, centre: np.ndarray, radius: float) -> tuple[np.ndarray, float]:
    """World -> (u, v, depth) for a distant light's orthographic shadow map over the scene's
    bounding sphere (`centre`, `radius`), and its half width."""
    forward = light.axis
    right, up = orthonormal_frame(forward)
    r = radius * 1.01
    eye = centre - forward * 2.0 * radius
    m = np.eye(4)
    m[0, :3], m[0, 3] = right / (2 * r), 0.5 - right @ centre / (2 * r)
    m[1, :3], m[1, 3] = up / (2 * r), 0.5 - up @ centre / (2 * r)
    m[2, :3], m[2, 3] = forward, -forward @ eye
    return m, r


def light_table(lights, slots, frames: dict[int, tuple[np.ndarray, float]]) -> np.ndarray:
    """(max(1, lights), LIGHT_FLOATS) float32: emitter i's `Light` (common.glsl) with its shadow
    `slots[i]` (-1 without maps) and, for a distant light, `frames[i]` (`distant_frame`). An emission
    beyond float32 becomes inf here; the render's finiteness check reports it."""
    table = np.zeros((max(1, len(lights)), LIGHT_FLOATS), dtype=np.float32)
    with np.errstate(over="ignore"):
        for i, light in enumerate(lights):
            frame, half_width = frames.get(i, (np.zeros((4, 4)), 0.0))
            radius = light.radius if light.kind == "sphere" else half_width
            table[i, 0:4] = (*light.position, KINDS[light.kind])
            table[i, 4:8] = (*light.axis, radius)
            table[i, 8:12] = (*light.radiant_intensity, slots[i])
            table[i, 12:16] = (math.radians(light.cone_angle), light.cone_softness, light.focus,
                               1.0 if light.shaping else 0.0)
            table[i, 16:20] = (*light.focus_tint, 0.0)      # common.glsl's focus_tint is an rgb in a vec4
            table[i, 20:24] = ((*light.lobe, LOBE_CELL) if light.lobe is not None else
                               (0.0, 0.0, 0.0, LOBE_DOME if light.background else 0.0))
            table[i, 24:40] = frame.T.reshape(-1)  # GLSL mat4 is column-major
    return table
