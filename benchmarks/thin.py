"""Stages whose shadows in the fog are thinner than a visibility scan's cells, for the render
benchmark (benchmarks/render_speed.py): a visibility scan that looks at its cells' ends only steps
over them. Each is a street-sized fog box around the camera with sphere lamps and a ground:

- mast: one lamp, five masts of 1-3 cm at 2-8 m from it (0.1-1.5 shadow-map texels at 1024 per face);
- wire: one lamp, six wires of 1 cm across the view at 1.5-6 m from it, level and slanted;
- fence: one lamp, a fence of 24 slats 1.5 cm wide 2.5 m from it, turned 0-75 degrees about the
  vertical and leaning 0-30 degrees, in a row across the view;
- harbour: three lamps among houses, masts with yards, rigging wires and a fence, the fog box around
  the camera (the shot of issue 25 rebuilt: its source is not in the repository).
"""

from __future__ import annotations

import math
from pathlib import Path

HEADER = """#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = 1
    upAxis = "Y"
)

def Xform "World"
{{
    def Camera "Camera"
    {{
        float focalLength = 18
        float horizontalAperture = 36
        float verticalAperture = 24
        float2 clippingRange = (0.05, 500)
        double3 xformOp:translate = (0, 1.7, 2)
        float3 xformOp:rotateXYZ = ({tilt}, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
    }}

    def Volume "Fog" (
        prepend apiSchemas = ["FogMediumAPI"]
    )
    {{
        float3[] extent = [(-20, -0.5, -40), (20, 15, 8)]
        float usdfog:extinction = 0.08
        float usdfog:albedo = 0.85
        float usdfog:ambient = 0.02
    }}

    def Mesh "Ground"
    {{
        int[] faceVertexCounts = [4]
        int[] faceVertexIndices = [0, 1, 2, 3]
        point3f[] points = [(-40, 0, 10), (40, 0, 10), (40, 0, -60), (-40, 0, -60)]
        color3f[] primvars:displayColor = [(0.2, 0.2, 0.21)]
    }}
{body}}}
"""


def _lamp(name, position, intensity=400.0, color=(1.0, 0.8, 0.55)):
    return f"""
    def SphereLight "{name}"
    {{
        float inputs:intensity = {intensity}
        color3f inputs:color = {color}
        float inputs:radius = 0.1
        bool inputs:normalize = 1
        double3 xformOp:translate = {position}
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }}
"""


def _box(name, centre, size, rotate=(0.0, 0.0, 0.0), color=(0.3, 0.3, 0.3)):
    """A Cube of size 1 scaled to `size`, turned by rotateXYZ `rotate` (degrees), at `centre`."""
    centre = tuple(round(float(c), 4) for c in centre)
    size = tuple(round(float(c), 4) for c in size)
    rotate = tuple(round(float(c), 3) for c in rotate)
    return f"""
    def Cube "{name}"
    {{
        double size = 1
        color3f[] primvars:displayColor = [{color}]
        double3 xformOp:translate = {centre}
        float3 xformOp:rotateXYZ = {rotate}
        double3 xformOp:scale = {size}
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ", "xformOp:scale"]
    }}
"""


def mast() -> str:
    lamp = (0.0, 5.0, -12.0)
    body = _lamp("Lamp", lamp)
    # (offset from the lamp in x and z, width): 1-3 cm at 2-8 m
    for k, (dx, dz, width) in enumerate([(2.0, 0.5, 0.01), (-3.0, -1.0, 0.015), (4.5, -2.0, 0.02),
                                         (-6.0, 1.5, 0.02), (7.5, -3.0, 0.03)]):
        body += _box(f"Mast{k}", (lamp[0] + dx, 4.0, lamp[2] + dz), (width, 8.0, width))
    return HEADER.format(tilt=8, body=body)


def wire() -> str:
    lamp = (0.0, 4.0, -12.0)
    body = _lamp("Lamp", lamp)
    # (height above the lamp, distance behind or before it, slope in degrees): 1 cm wires across the view
    for k, (dy, dz, slope) in enumerate([(1.5, 0.0, 0.0), (-1.2, 1.0, 0.0), (2.5, -1.0, 4.0),
                                         (-2.5, 2.0, -6.0), (4.0, -3.0, 10.0), (-1.8, -5.0, 2.0)]):
        body += _box(f"Wire{k}", (lamp[0], lamp[1] + dy, lamp[2] + dz), (40.0, 0.01, 0.01), (0.0, 0.0, slope))
    return HEADER.format(tilt=6, body=body)


def fence() -> str:
    lamp = (0.0, 2.5, -12.0)
    body = _lamp("Lamp", lamp)
    for k in range(24):
        x = -6.0 + 12.0 * k / 23
        turn, lean = 75.0 * ((k * 7) % 24) / 23, 30.0 * ((k * 5) % 24) / 23
        body += _box(f"Slat{k}", (lamp[0] + x, 1.2, lamp[2] + 2.5), (0.015, 2.2, 0.004), (0.0, turn, lean))
    return HEADER.format(tilt=4, body=body)


def harbour() -> str:
    lamps = [(-7.0, 5.5, -14.0), (1.0, 4.5, -10.0), (8.0, 6.0, -18.0)]
    body = "".join(_lamp(f"Lamp{k}", p, intensity=500.0) for k, p in enumerate(lamps))
    for k, (x, z, w, h, d) in enumerate([(-12, -22, 5, 7, 4), (-5, -24, 4, 9, 5), (3, -25, 6, 6, 4),
                                         (11, -23, 5, 10, 5), (-14, -12, 3, 4, 3)]):
        body += _box(f"House{k}", (x, h / 2, z), (w, h, d), color=(0.45, 0.3, 0.22))
    for k, (x, z, height) in enumerate([(-3.5, -13.0, 11.0), (4.0, -15.0, 13.0), (10.5, -12.0, 9.0), (-9.0, -17.0, 12.0)]):
        body += _box(f"Mast{k}", (x, height / 2, z), (0.04, height, 0.04))
        body += _box(f"Yard{k}", (x, height * 0.75, z), (3.0, 0.03, 0.03), (0.0, 20.0 * k - 30.0, 3.0))
        # rigging: a wire from the masthead down to the deck on either side
        for side in (-1, 1):
            run, drop = 2.5, height * 0.9
            length = math.hypot(run, drop)
            angle = math.degrees(math.atan2(drop, run)) * side
            body += _box(f"Stay{k}{'ab'[side > 0]}", (x + side * run / 2, height * 0.95 - drop / 2, z),
                         (length, 0.008, 0.008), (0.0, 0.0, -angle))
    for k in range(16):
        x = -4.0 + 8.0 * k / 15
        body += _box(f"Slat{k}", (x, 0.6, -7.0), (0.02, 1.2, 0.02), (0.0, 11.0 * k, 6.0 * (k % 5) - 12.0))
    return HEADER.format(tilt=10, body=body)


STAGES = {"mast": mast, "wire": wire, "fence": fence, "harbour": harbour}


def write(folder: Path, name: str) -> Path:
    path = Path(folder) / f"thin_{name}.usda"
    path.write_text(STAGES[name]())
    return path
