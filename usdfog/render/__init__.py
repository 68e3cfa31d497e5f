"""The headless ray caster (renderer.py's `Renderer`) and its parts; the names other modules import
from `usdfog.render`:

| module        | what it holds |
|---|---|
| renderer.py   | `Renderer`: set-up once per scene, the entry points (render, march_frame, render_pixels, decompose, render_frame, progressive, indirect_radiance, direct_light) |
| quadrature.py | `Quadrature`, `LightPath`, walk_steps, choose (the doubling search), loop costs and frame_batches, density defines: no GL |
| lighttable.py | the std430 light table (`light_table`, its `FIELDS` as common.glsl's `struct Light`), distant lights' frames: no GL |
| shadows.py    | the shadow atlas (`ShadowAtlas`) and, as numpy over the atlas read back, the shadows that reach the fog and scan.glsl's bounds |
| resources.py  | GL objects and programs (`Resources`), the one `Dispatcher` of pixel passes |
| records.py    | `RenderOptions`, `Parts`, `FrameParts`, `FrameStats`, `Refinement` |
"""

from .lighttable import LIGHT_FLOATS, LOBE_CELL, LOBE_DOME
from .quadrature import (BLOCK, BLOCK2, CLOSED_FORM_LOOPS, COARSE_SCAN, DEFAULT_TOLERANCE, DISPLAY_CLIP,
                         GRID_MAX_STEPS, GRID_STEPS_PER_VOXEL, LEAST_SCAN, LEVELS, LLVMPIPE_LOOP_LIMIT, MAX_EDGES,
                         LightPath, OverLoopBudget, Quadrature, walk_steps)
from .records import FrameParts, FrameStats, Parts, Refinement, RenderOptions
from .renderer import PREVIEW_STEPS, PREVIEW_STRIDE, TABLE_SIZE, TILE_PIXELS, Renderer
from .shadows import ATLAS_TEXELS

__all__ = ["ATLAS_TEXELS", "BLOCK", "BLOCK2", "CLOSED_FORM_LOOPS", "COARSE_SCAN", "DEFAULT_TOLERANCE", "DISPLAY_CLIP",
           "FrameParts", "FrameStats", "GRID_MAX_STEPS", "GRID_STEPS_PER_VOXEL", "LEAST_SCAN", "LEVELS",
           "LIGHT_FLOATS", "LLVMPIPE_LOOP_LIMIT", "LOBE_CELL", "LOBE_DOME", "LightPath", "MAX_EDGES",
           "OverLoopBudget", "PREVIEW_STEPS", "PREVIEW_STRIDE", "Parts", "Quadrature", "Refinement", "RenderOptions",
           "Renderer", "TABLE_SIZE", "TILE_PIXELS", "walk_steps"]
