"""One SHA-1 per image for the renderer's entry points over the examples and the suite's kinds of
stage, at small sizes: run it before and after a change to the renderer and compare the lists
(issue 22: the Renderer in parts renders bit for bit what the one class did).

    .venv/bin/python benchmarks/render_identity.py > after.txt
    PYTHONPATH=/work/main /work/main/.venv/bin/python benchmarks/render_identity.py > before.txt
    diff before.txt after.txt

Each line is `<stage> <entry point> <sha1>`, the SHA-1 of the float32 bytes the entry point returns
(every array of a result, in a fixed order). The stages: the three examples; tests/conftest.py's
kinds of stage: uniform fog with a sphere light, a distant light and an occluder, the same without
shadows, height fog, a density grid (written here from test_grids' analytic ramp), a rect light and a
dome, and multiple scattering. The script runs against the renderer's API before issue 22 point 5
(`medium=None` for no fog) and after (`fog=False`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))   # the suite's stage helpers

from usdfog.render import Quadrature, Renderer, RenderOptions  # noqa: E402
from usdfog.usd.read import read_scene  # noqa: E402

import conftest  # noqa: E402
from conftest import camera_usda, distant_light_usda, fog_usda, quad_usda, sphere_light_usda  # noqa: E402

W, H = 32, 24
STEPS = 24
OPTIONS = dict(steps=STEPS, shadow_size=64, area_samples=4, dome_samples=8, indirect_cells=300)
TOLERANCE = 0.5       # display steps: a few doublings at most, at these sizes
EXAMPLES = ("foggy_pier/foggy_pier.usda", "god_rays/god_rays.usda", "street_lamps/street_lamps.usda")


def sha(*arrays) -> str:
    h = hashlib.sha1()
    for a in arrays:
        if a is not None:
            h.update(np.ascontiguousarray(a, dtype=np.float32).tobytes())
    return h.hexdigest()


def no_fog(renderer) -> dict:
    """The keyword that renders without fog: fog=False since issue 22 point 5, medium=None before."""
    return {"fog": False} if "fog" in inspect.signature(renderer.render).parameters else {"medium": None}


def stages(folder: Path) -> dict[str, tuple[Path, dict]]:
    def write(name, body):
        path = folder / f"{name}.usda"
        path.write_text(conftest.HEADER + 'def Xform "World" {\n' + textwrap.indent(textwrap.dedent(body), "    ") + "\n}\n")
        return path

    ground = quad_usda("Ground", [(-6, -1.5, -6), (-6, -1.5, 6), (6, -1.5, 6), (6, -1.5, -6)], color=(0.6, 0.5, 0.4))
    blocker = quad_usda("Blocker", [(-0.6, 0.8, -0.6), (0.6, 0.8, -0.6), (0.6, 0.8, 0.6), (-0.6, 0.8, 0.6)])
    camera = camera_usda(translate=(0, 0.5, 8), focal=28)
    lamps = (sphere_light_usda("Lamp", (0.3, 2.2, 0.2), 300, extra="bool inputs:normalize = 1")
             + distant_light_usda("Sun", 2.0, (1, 0.9, 0.8), (-60, 20, 0)))
    uniform = camera + ground + blocker + lamps + fog_usda(0.12, 0.8, 0.02, (-5, -1.5, -5), (5, 3, 5))
    height = uniform.replace("float usdfog:ambient = 0.02", "float usdfog:ambient = 0.02\n"
                             "        float usdfog:height:falloff = 1.5\n        float usdfog:height:origin = 0.0")
    multiple = uniform.replace("float usdfog:ambient = 0.02", 'float usdfog:ambient = 0.02\n'
                               '        uniform token usdfog:scattering = "multiple"')
    area = (camera + ground + blocker + fog_usda(0.1, 0.8, 0.0, (-5, -1.5, -5), (5, 3, 5)) + """
    def RectLight "Panel" {
        float inputs:intensity = 20
        float inputs:width = 1
        float inputs:height = 0.5
        double3 xformOp:translate = (0, 2.2, 0)
        float3 xformOp:rotateXYZ = (-90, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
    }
    def DomeLight "Sky" {
        float inputs:intensity = 0.3
    }""")
    import test_grids   # the suite's grid helpers: a density the trilinear grid holds exactly
    test_grids.write_blob(folder / "cloud.vdb", density=test_grids.ramp)
    grid = (camera_usda() + quad_usda("Back", [(-8, -6, -15), (8, -6, -15), (8, 6, -15), (-8, 6, -15)])
            + sphere_light_usda("Lamp", (1.0, 2.0, -6.0), 400, extra="bool inputs:normalize = 1")
            + test_grids.grid_fog_usda(scale=1.0))
    found = {f"examples/{e.split('/')[0]}": (ROOT / "examples" / e, {}) for e in EXAMPLES}
    found.update({
        "uniform": (write("uniform", uniform), {}),
        "uniform-unshadowed": (folder / "uniform.usda", {"shadows": False}),
        "height": (write("height", height), {}),
        "grid": (write("grid", grid), {}),
        "area-dome": (write("area", area), {}),
        "multiple": (write("multiple", multiple), {}),
    })
    return found


def entry_points(name: str, path: Path, extra: dict):
    scene = read_scene(path)
    options = RenderOptions(**{**OPTIONS, **extra})
    rng = np.random.default_rng(5)
    pixels = np.stack([rng.integers(0, W, 57), rng.integers(0, H, 57)], axis=1).astype(np.int32)
    with Renderer(scene, W, H, options) as r:
        yield "render", sha(r.render())
        yield "render steps=8", sha(r.render(steps=8))
        yield "march_frame", sha(r.march_frame(tile_pixels=W * 7))
        yield "render_pixels", sha(r.render_pixels(pixels))
        if scene.medium is not None:
            yield "render no fog", sha(r.render(**no_fog(r)))
            thinner = scene.medium.with_values(scene.medium.extinction * 0.5, scene.medium.albedo, scene.medium.ambient)
            yield "render_pixels medium", sha(r.render_pixels(pixels, None, thinner, 12))
        lights = tuple(l.with_emission(l.intensity * 0.7, l.color) for l in scene.lights)
        yield "render_pixels lights", sha(r.render_pixels(pixels, lights))
        parts = r.decompose(pixels)
        yield "decompose", sha(parts.path_in_fog, parts.surface, parts.surface_path, parts.nodes, parts.node_path)
        if scene.medium is not None and scene.medium.kind == "uniform":
            from usdfog.render import TABLE_SIZE
            sigma = np.linspace(0.0, 0.5, TABLE_SIZE)
            table = r.decompose(pixels, sigma=sigma)
            yield "decompose table", sha(table.surface, table.table, table.slope)
        q, change = r.choose_quadrature(TOLERANCE)
        yield "choose_quadrature", f"{q} {change!r}"
        frame = r.render_frame(q, aovs=True, tile_pixels=W * 5)
        yield "render_frame aovs", sha(frame.beauty, frame.ambient, frame.transmittance, frame.fog, frame.surface,
                                       frame.fog_indirect, frame.surface_indirect)
        yield "render_frame cull", sha(r.render_frame(q, change=change, cull=TOLERANCE).beauty)
        yield "render_frame_pixels", sha(r.render_frame_pixels(pixels, Quadrature(panels=2, scan=r.map_scan())))
        yield "light_paths", " ".join(p.name() for p in r.light_paths())
        indirect = r.indirect_radiance(pixels)
        if indirect is not None:
            yield "indirect_radiance", sha(indirect)
        points = np.array([[0.0, 0.0, 0.0], [0.5, -1.0, 0.5], [1.0, 1.0, -1.0]])
        yield "direct_light", sha(r.direct_light(points, np.tile([0.0, 1.0, 0.0], (3, 1))))
    tolerant = dataclasses.replace(options, tolerance=TOLERANCE)
    with Renderer(scene, W, H, tolerant) as r:
        yield "render tolerance", sha(r.render())
        yield "progressive", " ".join(sha(f.image) for f in r.progressive(TOLERANCE))


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        for name, (path, extra) in stages(Path(tmp)).items():
            for entry, digest in entry_points(name, path, extra):
                print(f"{name} {entry} {digest}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
