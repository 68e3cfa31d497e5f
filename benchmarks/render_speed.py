"""Render speed and accuracy of usdfog's ray caster: the quadrature to a tolerance against the fixed
400-step march it replaces for full frames, both measured in one run on one machine.

    python benchmarks/render_speed.py [--quick] [--no-street] [--baseline TREE] [--out FILE.md]
    python benchmarks/render_speed.py --accuracy --baseline TODAY [--references DIR] [--out FILE.md]

`--baseline TREE` is a checkout of the commit to compare with (`git archive 98a75f6 | tar -x -C
/tmp/render-base`, or a worktree): its renderer runs in a subprocess with TREE first on
PYTHONPATH, on the same stages, in the same run. Without it the "before" columns are this tree's
own fixed-step march.

`--accuracy` runs part 0 only: every stage (the analytic ones at 1 and 3 lights, the street, the
thin-occluder stages of benchmarks/thin.py) at the default tolerance, TODAY's `render` default (a
checkout of the commit before) and this tree's in turn, both against a FINE_STEPS march in display
steps (max, 99.9th percentile, pixels above the tolerance), and `render --preview`'s times.

Three parts otherwise:
1. Analytic scenes (camera inside a fog box, 1, 3, 10 and 100 point-like sphere lights, shadows
   off and on; the shadows-on stages add a Cube behind the camera that shadows no camera ray, so
   the shadow maps are built and scanned yet the closed form stays exact), at 600x400 and
   2048x1080: time, and error against `usdfog.analytic.airlight` (pixels whose ray passes >=
   EXCLUDE from every light, a random subset beyond REFERENCE_BUDGET evaluations) and against a
   4096-step march (on PROBE pixels). A "before" render whose estimated time is above
   BEFORE_BUDGET seconds, and an "after" whose probe says it would take over AFTER_BUDGET, is
   timed on a band of rows and scaled to the frame (marked ~).
2. The shadows-off stages at 600x400 three ways: the closed form where it is exact (the
   default), the quadrature only, the closed form for every light it could take.
3. The street example (examples/street_lamps, shadowed lamps, posts and railings): the default
   600x400 render before and after, in turn STREET_ROUNDS times, with the largest error of each
   against a 4096-step march on every STREET_STRIDE-th row and column; 4096x2160 after; 200 lamps
   at 600x400 after.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BOX_MIN, BOX_MAX = (-10.0, -10.0, -10.0), (10.0, 10.0, 10.0)
SIGMA_T, ALBEDO = 0.15, 0.85
EXCLUDE = 0.1           # pixels whose ray passes closer than this to a light are not scored
PROBE = 512             # pixels compared with a 4096-step march in part 1
BEFORE_BUDGET = 20.0    # seconds: above this (estimated), a "before" render is timed on a band of rows
NS_PER_NODE = 130e-9    # the fixed-step march's cost per pixel, step and light, for that estimate
AFTER_BUDGET = 60.0     # seconds: above this (estimated from the probe), an "after" render is timed on a band
REFERENCE_BUDGET = 4e6  # pixel x light closed-form evaluations per row; above, a random subset of pixels is scored
STREET_STRIDE = 3
STREET_ROUNDS = 2       # the street's before and after, in turn
FINE_STEPS = 4096
MARCH_GROUP = max(1, 60000 // (FINE_STEPS + 64))   # lights a FINE_STEPS march's renderer took at once before (fine_march)
RESOLUTIONS = ((600, 400), (2048, 1080))
LIGHT_COUNTS = (1, 3, 10, 100)
BIG_LIGHTS = 100        # light counts above this are not run at 2048x1080
MANY = (200, 600, 400)  # the many-lamps row: lamps, width, height

STAGE = """#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = 1
    upAxis = "Y"
)

def Xform "World"
{{
    def Camera "Camera"
    {{
        float focalLength = 20
        float horizontalAperture = 36
        float verticalAperture = 24
    }}

    def Volume "Fog" (
        prepend apiSchemas = ["FogMediumAPI"]
    )
    {{
        float3[] extent = [{box_min}, {box_max}]
        float usdfog:extinction = {sigma_t}
        float usdfog:albedo = {albedo}
        float usdfog:ambient = 0
    }}
{lights}{occluder}}}
"""

LIGHT = """
    def SphereLight "Light{index}"
    {{
        float inputs:radius = 0.01
        bool treatAsPoint = true
        bool inputs:normalize = 1
        float inputs:intensity = {intensity}
        color3f inputs:color = {color}
        double3 xformOp:translate = {position}
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }}
"""

CUBE = """
    def Cube "Occluder"
    {
        double size = 1
        color3f[] primvars:displayColor = [(0.5, 0.5, 0.5)]
        double3 xformOp:translate = (0, 0, 6)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }
"""


def lights_for(count: int):
    """`count` lights in front of the camera, in frame and inside the box, the same for every run."""
    rng = np.random.default_rng(7)
    out = []
    for _ in range(count):
        z = rng.uniform(-9.0, -2.5)
        x, y = rng.uniform(-0.8, 0.8) * -z, rng.uniform(-0.5, 0.5) * -z
        out.append(((round(float(x), 3), round(float(y), 3), round(float(z), 3)),
                    tuple(round(float(c), 3) for c in rng.uniform(0.3, 1.0, 3)),
                    round(float(rng.uniform(200, 600)) * 3 / max(3, count), 3)))
    return out


def write_stage(folder: Path, count: int, occluder: bool) -> Path:
    lights = "".join(LIGHT.format(index=i, position=p, color=c, intensity=s)
                     for i, (p, c, s) in enumerate(lights_for(count)))
    text = STAGE.format(box_min=BOX_MIN, box_max=BOX_MAX, sigma_t=SIGMA_T, albedo=ALBEDO, lights=lights,
                        occluder=CUBE if occluder else "")
    path = folder / f"fog_{count}{'_occluder' if occluder else ''}.usda"
    path.write_text(text)
    return path


# -- a worker: runs with either tree on sys.path ------------------------------------------------------

def worker(spec: dict) -> dict:
    """Time a fixed-step render of spec's stage: the whole frame, or rows [y0, y1) scaled to it."""
    from usdfog import gl
    from usdfog.render import Renderer, RenderOptions
    from usdfog.usd.read import read_scene

    if spec.get("shaders"):
        # An editable install maps usdfog.shaders to the installed tree's shaders/ whatever
        # PYTHONPATH says: read the baseline's own.
        gl.shader_dir = lambda: Path(spec["shaders"])
    scene = read_scene(spec["stage"])
    if spec.get("many"):
        scene = many_lamps(scene)
    w, h = spec["size"]
    ctx = gl.default_context()
    if spec.get("tolerance"):
        return _default_render(scene, w, h, spec.get("save"), spec.get("scored"), spec.get("budget"))
    with Renderer(scene, w, h, RenderOptions(steps=spec["steps"], shadows=spec["shadows"]), ctx=ctx) as r:
        y0, y1 = spec.get("rows", (0, h))
        ys, xs = np.mgrid[y0:y1, 0:w]
        pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
        r.render_pixels(pixels[:64])                    # warm-up: llvmpipe compiles on first dispatch
        started, cpu = time.perf_counter(), sum(os.times()[:2])
        try:
            image = r.render_pixels(pixels)
        except Exception as exc:  # the baseline refuses lights x steps above llvmpipe's loop limit
            return {"error": str(exc).split(": ", 1)[-1]}
        seconds = (time.perf_counter() - started) * h / (y1 - y0)
        cpu = (sum(os.times()[:2]) - cpu) * h / (y1 - y0)
        if spec.get("save"):
            np.save(spec["save"], image.reshape(y1 - y0, w, 3))
    return {"seconds": seconds, "cpu": cpu, "scaled": (y1 - y0) != h}


def _default_render(scene, w, h, save=None, scored=None, budget=None) -> dict:
    """`render`'s default frame (choose_quadrature, then render_frame with the lights below the
    tolerance left out), timed after a warm-up dispatch that compiles the programs; the image saved
    to `save` (.npy). Both trees have this API, so the baseline's runs here in its subprocess.
    With `budget` (seconds) and `scored` (pixels, (N, 2)): where the probe pixels say the frame would
    take longer, a band of rows through the middle is timed and scaled to the frame (`scaled`), and
    the image saved has the scored pixels only (render_frame_pixels there: a pixel's value does not
    depend on what else is rendered), zeros elsewhere."""
    from usdfog.render import DEFAULT_TOLERANCE, Quadrature, Renderer, RenderOptions

    with Renderer(scene, w, h, RenderOptions(tolerance=DEFAULT_TOLERANCE)) as r:
        r.render_frame_pixels(r.probe_pixels(64), Quadrature())      # llvmpipe compiles here
        started, cpu = time.perf_counter(), sum(os.times()[:2])
        q, change = r.choose_quadrature(DEFAULT_TOLERANCE)
        estimate = 0.0
        if budget is not None:
            probe = r.probe_pixels()
            t0, c0 = time.perf_counter(), sum(os.times()[:2])
            r.render_frame_pixels(probe, q, cull=DEFAULT_TOLERANCE)
            estimate = (time.perf_counter() - t0) * w * h / len(probe)
            # the probe's render is not the frame's
            started, cpu = started + (time.perf_counter() - t0), cpu + (sum(os.times()[:2]) - c0)
        if budget is None or estimate <= budget:
            image = r.render_frame(q, change=change, cull=DEFAULT_TOLERANCE).beauty
            out = {"seconds": time.perf_counter() - started, "cpu": sum(os.times()[:2]) - cpu, "scaled": False,
                   "quadrature": r.last_frame.describe()}
        else:
            choose, choose_cpu = time.perf_counter() - started, sum(os.times()[:2]) - cpu
            band = max(1, int(h * budget / estimate))
            y0 = h // 2 - band // 2
            ys, xs = np.mgrid[y0:y0 + band, 0:w]
            pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
            t0, c0 = time.perf_counter(), sum(os.times()[:2])
            for k in range(0, len(pixels), 1 << 16):
                r.render_frame_pixels(pixels[k:k + (1 << 16)], q, cull=DEFAULT_TOLERANCE)
            out = {"seconds": choose + (time.perf_counter() - t0) * h / band,
                   "cpu": choose_cpu + (sum(os.times()[:2]) - c0) * h / band, "scaled": True,
                   "quadrature": f"{q.describe()} (a band of {band} rows timed)"}
            scored = np.load(scored) if isinstance(scored, str) else np.asarray(scored, dtype=np.int32)
            image = np.zeros((h, w, 3), np.float32)
            for k in range(0, len(scored), 1 << 16):
                part = scored[k:k + (1 << 16)]
                image[part[:, 1], part[:, 0]] = r.render_frame_pixels(part, q, cull=DEFAULT_TOLERANCE)
    if save:
        np.save(save, image)
    return out


def run_worker(spec: dict, tree: Path | None) -> dict:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
        spec = dict(spec, shaders=str(Path(tree) / "shaders"))
    done = subprocess.run([sys.executable, __file__, "--worker", json.dumps(spec)], env=env, capture_output=True,
                          text=True, cwd=tree or ROOT)
    if done.returncode:
        raise SystemExit(f"worker failed: {done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


# -- references ------------------------------------------------------------------------------------

def closed_form(scene, width, height, index=None):
    """The closed form at every pixel, or at the flat pixel indices `index`, and which are scored."""
    from usdfog import camera as cam
    from usdfog.analytic import airlight

    index = np.arange(width * height) if index is None else np.asarray(index)
    xs, ys = index % width, index // width
    o, d = cam.primary_rays(scene.camera, width, height, np.stack([xs + 0.5, ys + 0.5], axis=1))
    m = scene.medium
    with np.errstate(divide="ignore"):
        inv = 1.0 / d
    t_exit = np.maximum((np.array(BOX_MIN) - o) * inv, (np.array(BOX_MAX) - o) * inv).min(axis=1)
    L = np.zeros((len(o), 3))
    keep = np.ones(len(o), dtype=bool)
    for light in scene.lights:
        L += airlight(m.extinction, m.albedo, light.radiant_intensity, o, d, light.position, np.zeros(len(o)), t_exit)
        t = np.clip(np.einsum("ij,ij->i", light.position - o, d), 0.0, t_exit)
        keep &= np.linalg.norm(o + t[:, None] * d - light.position, axis=1) >= EXCLUDE
    return L, keep


def fine_march(scene, width, height, pixels, shadows=True):
    """A FINE_STEPS fixed-step march at `pixels`, by one renderer of the whole scene: its shadow
    maps are the frame's (Renderer batches the march's lights under llvmpipe's loop limit itself).
    Lights marched in groups of MARCH_GROUP by renderers of their own, as before, got other maps
    where many share the atlas (a group of 14 lamps 632 texels a face, the frame's 200 lamps 81):
    other shadows, not the frame's scene. The maps are checked against a default renderer's, texel
    for texel (SystemExit where one differs): the same scene, marched finely."""
    from usdfog.render import Renderer, RenderOptions

    with Renderer(scene, width, height, RenderOptions(shadows=shadows)) as frame, \
            Renderer(scene, width, height, RenderOptions(steps=FINE_STEPS, shadows=shadows)) as march:
        for e in range(len(march.emitters.lights)):
            mine, theirs = march.shadow_maps(e), frame.shadow_maps(e)
            if (mine is None) != (theirs is None) or mine is not None and not np.array_equal(mine, theirs):
                raise SystemExit(f"fine_march: {march.emitters.lights[e].path}'s shadow maps are not the frame's")
        return march.render_pixels(pixels).astype(np.float64)


# -- part 1 ------------------------------------------------------------------------------------------

def after_row(scene, width, height, shadows, options=None, patch=None):
    """The default render: the quadrature's choice, then the frame, or a band of rows scaled to it
    where the probe pixels say the frame would take over AFTER_BUDGET (the probe's own render is
    not counted). Returns (image or band, its first row, quadrature, change, choose s, render s,
    CPU s, {methods, batches}, scaled)."""
    from usdfog.render import DEFAULT_TOLERANCE, Quadrature, Renderer, RenderOptions

    with Renderer(scene, width, height, options or RenderOptions(shadows=shadows)) as r:
        if patch:
            patch(r)
        r.render_frame_pixels(r.probe_pixels(64), Quadrature())      # warm-up: llvmpipe compiles here
        started, cpu = time.perf_counter(), sum(os.times()[:2])
        q, change = r.choose_quadrature(DEFAULT_TOLERANCE)
        choose, cpu = time.perf_counter() - started, sum(os.times()[:2]) - cpu
        probe = r.probe_pixels()
        t0 = time.perf_counter()
        r.render_frame_pixels(probe, q, cull=DEFAULT_TOLERANCE)
        estimate = (time.perf_counter() - t0) * width * height / len(probe)
        started, cpu0 = time.perf_counter(), sum(os.times()[:2])
        if estimate <= AFTER_BUDGET:
            image, y0, scale = r.render_frame(q, change=change, cull=DEFAULT_TOLERANCE).beauty, 0, 1.0
        else:
            band = max(1, int(height * AFTER_BUDGET / estimate))
            y0, scale = height // 2 - band // 2, height / band
            ys, xs = np.mgrid[y0:y0 + band, 0:width]
            pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
            image = r.render_frame_pixels(pixels, q, cull=DEFAULT_TOLERANCE).reshape(band, width, 3)
        seconds = (time.perf_counter() - started) * scale
        cpu += (sum(os.times()[:2]) - cpu0) * scale
        culled = r._culled(DEFAULT_TOLERANCE, None, r.scene.medium)
        paths = r.light_paths()
        stats = dict(methods=tuple("culled" if i in culled else p.name() for i, p in enumerate(paths)),
                     batches=len(r._frame_batches(q, False, paths, culled)))
    return image, y0, q, change, choose, seconds, cpu, stats, scale != 1.0


def _describe_methods(methods) -> str:
    counts = {m: methods.count(m) for m in dict.fromkeys(methods)}
    return ", ".join(f"{n} {m}" for m, n in counts.items())


def _scored(scene, width, height, y0, rows):
    """Closed form and flat pixel indices scored in rows [y0, y0 + rows): every pixel, or a
    random subset within REFERENCE_BUDGET evaluations."""
    index = np.arange(y0 * width, (y0 + rows) * width)
    most = int(REFERENCE_BUDGET / max(1, len(scene.lights)))
    if len(index) > most:
        index = np.sort(np.random.default_rng(11).choice(index, size=most, replace=False))
    ref, keep = closed_form(scene, width, height, index)
    return index[keep], ref[keep]


def part1(folder: Path, tree: Path | None, resolutions, counts, log) -> list[dict]:
    from usdfog.usd.read import read_scene

    rows = []
    for width, height in resolutions:
        for count in counts:
            if width * height > 600 * 400 and count > BIG_LIGHTS:
                continue
            for shadows in (False, True):
                path = write_stage(folder, count, shadows)
                scene = read_scene(path)
                image, y0, q, change, choose, seconds, cpu, stats, scaled = after_row(scene, width, height, shadows)
                index, ref = _scored(scene, width, height, y0, image.shape[0])
                mine = image.reshape(-1, 3)[index - y0 * width]
                rel = (np.abs(mine - ref) / ref).max(axis=1)
                rng = np.random.default_rng(3)
                pick = rng.choice(len(index), size=min(PROBE, len(index)), replace=False)
                pixels = np.stack([index[pick] % width, index[pick] // width], axis=1).astype(np.int32)
                fine = fine_march(scene, width, height, pixels, shadows)
                scale = np.abs(fine).max()
                err_fine = float(np.abs(mine[pick] - fine).max() / scale)
                estimate = width * height * count * 400 * NS_PER_NODE
                spec = {"stage": str(path), "size": [width, height], "steps": 400, "shadows": shadows}
                if estimate > BEFORE_BUDGET:
                    band = max(1, int(height * BEFORE_BUDGET / estimate))
                    spec["rows"] = [height // 2 - band // 2, height // 2 - band // 2 + band]
                else:
                    spec["save"] = str(folder / "before.npy")
                before = run_worker(spec, tree)
                row = dict(size=f"{width}x{height}", lights=count, shadows=shadows, choose=choose, seconds=seconds,
                           quadrature=q, change=change, batches=stats["batches"], methods=stats["methods"],
                           scaled=scaled, rel_median=float(np.median(rel)), rel_max=float(rel.max()),
                           err_fine=err_fine, before=before, cpu=cpu)
                if "save" in spec and "seconds" in before:
                    old = np.load(spec["save"]).reshape(-1, 3)[index]
                    row["before_rel_max"] = float((np.abs(old - ref) / ref).max(axis=1).max())
                    row["before_err_fine"] = float(np.abs(old[pick] - fine).max() / scale)
                rows.append(row)
                log(f"{width}x{height} {count} lights shadows {'on' if shadows else 'off'}: after {choose:.2f}+"
                    f"{seconds:.2f} s{' (band, scaled)' if scaled else ''} ({q.describe()}; "
                    f"{_describe_methods(stats['methods'])}), before {before}")
    return rows


def closed_form_rows(folder: Path, counts, log, size=(600, 400)) -> list[dict]:
    """The unshadowed stages three ways: the closed form where it holds exactly (the default),
    the quadrature for every light, and the closed form for every light it could take if rays
    through a lamp's sphere did not count (they are not scored: EXCLUDE)."""
    from usdfog.render import RenderOptions
    from usdfog.usd.read import read_scene

    width, height = size
    out = []
    ways = (("default (closed form where exact)", RenderOptions(shadows=False), None),
            ("quadrature only", RenderOptions(shadows=False, closed_form=False), None),
            ("closed form, rays through lamps too", RenderOptions(shadows=False),
             lambda r: setattr(r, "_core_rays", lambda i: False)))
    for count in counts:
        scene = read_scene(write_stage(folder, count, False))
        scored = None
        for name, options, patch in ways:
            image, y0, q, change, choose, seconds, cpu, stats, scaled = after_row(scene, width, height, False,
                                                                                  options, patch)
            if scored is None or scored[0] != (y0, image.shape[0]):
                scored = ((y0, image.shape[0]), *_scored(scene, width, height, y0, image.shape[0]))
            _, index, ref = scored
            rel = (np.abs(image.reshape(-1, 3)[index - y0 * width] - ref) / ref).max(axis=1)
            out.append(dict(lights=count, way=name, choose=choose, seconds=seconds, cpu=cpu, scaled=scaled,
                            quadrature=q, methods=_describe_methods(stats["methods"]),
                            rel_median=float(np.median(rel)), rel_max=float(rel.max())))
            log(f"closed form {count} lights, {name}: {choose:.2f}+{seconds:.2f} s, {out[-1]['methods']}, "
                f"rel max {rel.max():.2e}")
    return out


def many_lamps(scene):
    """The street's scene with MANY[0] lamps scattered in its fog box (copies of its own, 1/20 as
    bright), shadowed by its geometry: the same for every run and either tree."""
    rng = np.random.default_rng(5)
    lo, hi = scene.medium.box_min, scene.medium.box_max
    lamps = tuple(dataclasses.replace(scene.lights[i % len(scene.lights)],
                                      path=f"/World/Lights/Lamp{i}",
                                      position=np.array([rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1]),
                                                         rng.uniform(lo[2], hi[2])]),
                                      intensity=scene.lights[i % len(scene.lights)].intensity / 20)
                  for i in range(MANY[0]))
    return dataclasses.replace(scene, lights=lamps)


# -- part 2 ------------------------------------------------------------------------------------------

def part2(folder: Path, tree: Path | None, log, big=True) -> dict:
    from usdfog.render import DEFAULT_TOLERANCE, Quadrature, Renderer, RenderOptions
    from usdfog.usd.read import read_scene

    stage = ROOT / "examples/street_lamps/street_lamps.usda"
    scene = read_scene(stage)
    from usdfog import camera as cam
    w, h = cam.default_resolution(scene.camera)
    out = {"size": f"{w}x{h}", "rounds": []}
    # before and after in turn, STREET_ROUNDS times: the machine's other load falls on both alike
    for k in range(STREET_ROUNDS):
        before = run_worker({"stage": str(stage), "size": [w, h], "steps": 400, "shadows": True,
                             "save": str(folder / "street_before.npy")}, tree)
        with Renderer(scene, w, h, RenderOptions(tolerance=DEFAULT_TOLERANCE)) as r:
            r.render_frame_pixels(r.probe_pixels(64), Quadrature())
            started, cpu = time.perf_counter(), sum(os.times()[:2])
            image = r.render()
            out["rounds"].append(dict(before=before["seconds"], before_cpu=before["cpu"],
                                      after=time.perf_counter() - started, after_cpu=sum(os.times()[:2]) - cpu))
            log(f"street round {k + 1}: {out['rounds'][-1]}")
            if k < STREET_ROUNDS - 1:
                continue
            out["quadrature"], out["change"] = r.last_frame.describe(), r.last_frame.change
            ys, xs = np.mgrid[0:h:STREET_STRIDE, 0:w:STREET_STRIDE]
            pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
            started = time.perf_counter()
            fine = r.render_pixels(pixels, steps=FINE_STEPS)
            out["fine_seconds"] = time.perf_counter() - started
    old = np.load(folder / "street_before.npy")
    for key in ("before", "before_cpu", "after", "after_cpu"):
        out[key] = min(r[key] for r in out["rounds"])
    sub = lambda img: img[pixels[:, 1], pixels[:, 0]].astype(np.float64)
    out["err_before"] = float(np.abs(sub(old) - fine).max())
    out["err_after"] = float(np.abs(sub(image) - fine).max())
    out["rms_before"] = float(np.sqrt(np.mean((sub(old) - fine) ** 2)))
    out["rms_after"] = float(np.sqrt(np.mean((sub(image) - fine) ** 2)))
    out["peak"] = float(fine.max())
    log(f"street: {out}")
    if big:
        with Renderer(scene, 4096, 2160, RenderOptions(tolerance=DEFAULT_TOLERANCE)) as r:
            started = time.perf_counter()
            r.render()
            out["4k"] = time.perf_counter() - started
            out["4k_quadrature"] = r.last_frame.describe()
            out["4k_tiles"] = r.last_frame.tiles
        log(f"4096x2160: {out['4k']:.1f} s")
    # 200 lamps along the street's fog, shadowed by its geometry
    many = many_lamps(scene)
    with Renderer(many, MANY[1], MANY[2], RenderOptions(tolerance=DEFAULT_TOLERANCE)) as r:
        started = time.perf_counter()
        image = r.render()
        out["200"] = time.perf_counter() - started
        out["200_batches"] = r.last_frame.batches
        out["200_quadrature"] = r.last_frame.describe()
        out["200_finite"] = bool(np.isfinite(image).all())
    log(f"200 lamps: {out['200']:.1f} s")
    return out


# -- part 0: today's default against this tree's, and both against a 4096-step march ------------------

ACCURACY_ROUNDS = 2      # today's and this tree's default render, in turn
THIN_SIZE = (300, 200)   # the thin-occluder stages: every pixel against the march
ANALYTIC_ROW_STRIDE = 4  # the analytic stages (600x400, 1 and 3 lights): every 4th row against the march, all columns
STREET_ROW_STRIDE = 4    # the street (600x400): every 4th row
# The pixels scored (every n-th row, m-th column) where the march would take minutes otherwise
# (it costs about pixels x lights x FINE_STEPS): about 1e5 pixel-lights each at 600x400, 3e4 above.
ANALYTIC_GRID = {(600, 1): (4, 1), (600, 3): (4, 1), (600, 10): (4, 6), (600, 100): (16, 16),
                 (2048, 1): (8, 8), (2048, 3): (16, 16), (2048, 10): (24, 32), (2048, 100): (96, 96)}
STREET_4K_GRID = (32, 32)
MANY_GRID = (40, 40)
FRAME_BUDGET = 30.0      # seconds: a frame the probe says would take longer is timed on a band of rows (~)


def display(linear):
    """choose_quadrature's display values: sRGB in steps of 1/255 of the radiance clipped at DISPLAY_CLIP."""
    from usdfog.render import DISPLAY_CLIP

    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, DISPLAY_CLIP)
    return 255.0 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def march_reference(scene, stage: Path, width, height, row_stride, cache: Path | None, log, col_stride=1,
                    salt=""):
    """A FINE_STEPS march on every `row_stride`-th row and `col_stride`-th column: (pixels, radiance,
    seconds). With `cache`, kept there under a hash of the stage's text (and `salt`, for a scene
    changed in code), the size, the pixels, the step count and the march's shaders (the reference
    depends on nothing else)."""
    import hashlib
    from usdfog import shaders

    ys, xs = np.mgrid[0:height:row_stride, 0:width:col_stride]
    pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
    grid = f"{row_stride}" if col_stride == 1 else f"{row_stride}x{col_stride}"
    key = hashlib.sha1(stage.read_bytes() + salt.encode() + f"{width}x{height}/{grid}/{FINE_STEPS}".encode()
                       + b"".join((Path(shaders.__file__).parent / name).read_bytes()
                                  for name in ("march.glsl", "raycast.glsl", "medium.glsl", "common.glsl"))).hexdigest()
    if len(scene.lights) > MARCH_GROUP:
        # marched with the frame's maps (fine_march): references made before, in groups of
        # MARCH_GROUP lights with maps of their own, are not reused
        key = hashlib.sha1(f"{key}/frame-maps".encode()).hexdigest()
    path = cache / f"march-{key[:16]}.npy" if cache else None
    if path is not None and path.exists():
        return pixels, np.load(path), 0.0
    started = time.perf_counter()
    reference = fine_march(scene, width, height, pixels)
    seconds = time.perf_counter() - started
    log(f"reference {stage.name}{salt} {width}x{height} ({len(pixels)} pixels): {seconds:.0f} s")
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, reference)
    return pixels, reference, seconds


def _errors(image, pixels, reference) -> dict:
    from usdfog.render import DEFAULT_TOLERANCE

    err = np.abs(display(image[pixels[:, 1], pixels[:, 0]]) - display(reference)).max(axis=1)
    worst = int(np.argmax(err))
    return dict(max=float(err.max()), p999=float(np.percentile(err, 99.9)), over=int((err > DEFAULT_TOLERANCE).sum()),
                worst=(int(pixels[worst, 0]), int(pixels[worst, 1])), scored=len(err))


def part0(folder: Path, tree: Path | None, log, cache: Path | None, quick=False, street=True, only=(),
          references_only=False) -> list[dict]:
    """Every stage at the default tolerance, today's renderer (the baseline tree, in a subprocess)
    and this tree's in turn, ACCURACY_ROUNDS times (the best of each kept), and both frames against
    a FINE_STEPS march: the analytic stages (1 and 3 lights, shadows off and on), the street, and
    the thin-occluder stages of benchmarks/thin.py."""
    import importlib.util
    from usdfog.usd.read import read_scene

    spec = importlib.util.spec_from_file_location("thin", Path(__file__).with_name("thin.py"))
    thin = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(thin)
    street_stage = ROOT / "examples/street_lamps/street_lamps.usda"
    # (label, stage, size, (row stride, column stride) of the pixels scored, rounds, many lamps)
    analytic = [(f"analytic, {c} light{'s' if c > 1 else ''}, shadows {'on' if on else 'off'}",
                 write_stage(folder, c, on), (w, h), ANALYTIC_GRID[(w, c)],
                 ACCURACY_ROUNDS if w * h * c <= 240000 * 3 else 1, False)
                for (w, h) in RESOLUTIONS for c in LIGHT_COUNTS for on in (False, True)]
    # the thin-occluder stages and the street first, then the analytic ones, then the largest frames
    stages = [(f"thin: {name}", thin.write(folder, name), THIN_SIZE, (1, 1), ACCURACY_ROUNDS, False) for name in thin.STAGES]
    if street:
        stages += [("street (examples/street_lamps)", street_stage, (600, 400), (STREET_ROW_STRIDE, 1), ACCURACY_ROUNDS, False)]
    stages += analytic
    if street:
        stages += [("street (examples/street_lamps)", street_stage, (4096, 2160), STREET_4K_GRID, 1, False),
                   (f"street, {MANY[0]} lamps", street_stage, MANY[1:], MANY_GRID, 1, True)]
    if quick:     # the street and the thin-occluder stages
        stages = [s for s in stages if not s[0].startswith("analytic") and s[2] == (600, 400) or s[0].startswith("thin")]
    if only:
        stages = [s for s in stages if any(o in f"{s[0]} {s[2][0]}x{s[2][1]}" for o in only)]
    rows = []
    for label, stage, (w, h), (row_stride, col_stride), rounds_wanted, many in stages:
        scene = read_scene(stage)
        if many:
            scene = many_lamps(scene)
        pixels, reference, ref_seconds = march_reference(scene, stage, w, h, row_stride, cache, log, col_stride,
                                                         f"/many{MANY[0]}" if many else "")
        if references_only:
            continue
        rounds = []
        np.save(folder / "scored.npy", pixels)
        for k in range(rounds_wanted):
            before = run_worker({"stage": str(stage), "size": [w, h], "tolerance": True, "many": many,
                                 "save": str(folder / "today.npy"), "budget": FRAME_BUDGET,
                                 "scored": str(folder / "scored.npy")}, tree)
            after = _default_render(scene, w, h, str(folder / "after.npy"), pixels, FRAME_BUDGET)
            rounds.append((before, after))
            log(f"{label} {w}x{h}: today {before['seconds']:.2f} s ({before['cpu']:.2f} CPU s), "
                f"this tree {after['seconds']:.2f} s ({after['cpu']:.2f} CPU s)")
        best = lambda side, key: min(r[side][key] for r in rounds)
        row = dict(label=label, size=f"{w}x{h}", stride=(row_stride, col_stride), scored=len(pixels), rounds=rounds_wanted,
                   today_scaled=rounds[-1][0]["scaled"], after_scaled=rounds[-1][1]["scaled"],
                   today=best(0, "seconds"), today_cpu=best(0, "cpu"), after=best(1, "seconds"), after_cpu=best(1, "cpu"),
                   today_q=rounds[-1][0]["quadrature"], after_q=rounds[-1][1]["quadrature"],
                   today_err=_errors(np.load(folder / "today.npy"), pixels, reference),
                   after_err=_errors(np.load(folder / "after.npy"), pixels, reference))
        log(f"{label}: {row}")
        rows.append(row)
    return rows


def preview_timing(log, tree: Path | None = None, rounds: int = 2) -> dict:
    """Time to the first image and to the frame at the tolerance on the street (600x400), for this
    tree and `tree` (today's) in turn, `rounds` times, each from the launch of a fresh process:
    - `usdfog render --preview` (to a PNG): when it says it wrote the coarse and the full frame (its
      stderr read as it comes), and the progressive render's own times (from its start, after the
      set-up);
    - the draw page (`usdfog draw --no-browser`, benchmarks/draw_load.py's server): when its URL is
      printed, and when /api/images/scene.png?quality=preview and ?quality=fine first answer 200
      (polled every 0.05 s).
    With each time the CPU seconds the process had used by then, its children with it (the draw
    page's GL worker), and the load average when the process was launched."""
    import importlib.util
    import queue
    import re
    import threading

    import psutil

    def cpu(pid) -> float | None:
        """User + system seconds of `pid` and its living children (threads included)."""
        try:
            root = psutil.Process(pid)
            return sum(sum(q.cpu_times()[:2]) for q in [root, *root.children(recursive=True)])
        except psutil.Error:
            return None

    spec = importlib.util.spec_from_file_location("draw_load", Path(__file__).with_name("draw_load.py"))
    draw_load = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(draw_load)
    stage = ROOT / "examples/street_lamps/street_lamps.usda"
    sides = [("this", None)] + ([("today", tree)] if tree is not None else [])
    out = {"size": "600x400", "rounds": []}
    for k in range(rounds):
        for side, where in sides:
            env = dict(os.environ)
            if where is not None:
                env["PYTHONPATH"] = str(where) + os.pathsep + env.get("PYTHONPATH", "")
            with tempfile.TemporaryDirectory(prefix="usdfog-preview-") as tmp:
                load = os.getloadavg()[0]
                started = time.perf_counter()
                proc = subprocess.Popen([sys.executable, "-m", "usdfog", "render", str(stage), "-o",
                                         str(Path(tmp) / "street.png"), "--preview"], env=env, cwd=where or ROOT,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                seen = {}
                for line in proc.stderr:
                    m = re.search(r"wrote the (\w+) frame .* after ([0-9.]+) s", line)
                    if m:
                        seen[m.group(1)] = (time.perf_counter() - started, float(m.group(2)), cpu(proc.pid))
                proc.wait()
                draw_load_avg = os.getloadavg()[0]
                launched = time.perf_counter()
                draw = draw_load.Draw(Path(tmp), where)
                url, url_cpu = draw.started - launched, cpu(draw.proc.pid)
                first = {}
                while len(first) < 2 and time.perf_counter() - started < 600:
                    for quality in ("preview", "fine"):
                        if quality not in first:
                            status, _ = draw.request("GET", f"/api/images/scene.png?quality={quality}")
                            if status == 200:
                                first[quality] = (time.perf_counter() - draw.started, cpu(draw.proc.pid))
                    time.sleep(0.05)
                draw.close()
            row = dict(side=side, round=k + 1, load=load, cli_coarse=seen.get("coarse", (None, None, None)),
                       cli_full=seen.get("full", (None, None, None)), draw_load=draw_load_avg, draw_url=url,
                       draw_url_cpu=url_cpu, draw_preview=first.get("preview", (None, None)),
                       draw_fine=first.get("fine", (None, None)))
            out["rounds"].append(row)
            log(f"preview {row}")
    return out


PREVIEW_ERROR_STEPS = (8, 16, 24, 32, 64)


def preview_error(log) -> list[str]:
    """The coarse frame's error against the final one on the street (600x400), in display steps:
    at its rays (the centre of each PREVIEW_STRIDE block: the coarse pass's own error) and over the
    image (each block filled with its ray's value: what the page shows), for the fixed-step march
    at PREVIEW_ERROR_STEPS and for the frame quadrature's coarse pass before it (Quadrature()'s
    panels at the maps' scan); with each pass's CPU seconds, its programs already compiled but the
    march's (the first march below compiles it)."""
    from usdfog.render import DEFAULT_TOLERANCE, PREVIEW_STEPS, PREVIEW_STRIDE, Quadrature, Renderer, RenderOptions
    from usdfog.usd.read import read_scene

    scene = read_scene(ROOT / "examples/street_lamps/street_lamps.usda")
    w, h, stride = 600, 400, PREVIEW_STRIDE
    centres = lambda n: np.minimum(np.arange(-(-n // stride)) * stride + stride // 2, n - 1)
    ys, xs = np.meshgrid(centres(h), centres(w), indexing="ij")
    pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
    lines = ["", f"### The coarse frame's error against the final one: the street ({w}x{h})", "",
             f"- display steps (as above) of the coarse frame against the frame at the tolerance: at its rays (one per "
             f"{stride} x {stride} block) and over the image (each block its ray's value); CPU s: the coarse pass's, "
             f"the frame program already compiled, the march's compile in the first march row "
             f"(the default: {PREVIEW_STEPS} steps)", "",
             "| coarse pass | CPU s | at the rays: max | 99% | mean | image: max | 99% | mean |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    with Renderer(scene, w, h, RenderOptions(tolerance=DEFAULT_TOLERANCE)) as r:
        final = r.render()
        at = final[pixels[:, 1], pixels[:, 0]]
        ways = [("frame quadrature, Quadrature() at the maps' scan (before)",
                 lambda: r.render_frame_pixels(pixels, dataclasses.replace(Quadrature(), scan=r.map_scan()),
                                               cull=DEFAULT_TOLERANCE))]
        ways += [(f"march, {n} steps", lambda n=n: r.render_pixels(pixels, steps=n)) for n in PREVIEW_ERROR_STEPS]
        for name, call in ways:
            cpu = sum(os.times()[:2])
            values = call()
            cpu = sum(os.times()[:2]) - cpu
            rays = np.abs(display(values) - display(at)).max(axis=1)
            image = np.repeat(np.repeat(values.reshape(xs.shape + (3,)), stride, 0), stride, 1)[:h, :w]
            whole = np.abs(display(image) - display(final)).max(axis=2)
            lines.append(f"| {name} | {cpu:.2f} | {rays.max():.3f} | {np.percentile(rays, 99):.3f} | {rays.mean():.4f} "
                         f"| {whole.max():.2f} | {np.percentile(whole, 99):.2f} | {whole.mean():.3f} |")
            log(lines[-1])
    return lines + [""]


def accuracy_table(rows, preview, tree) -> list[str]:
    from usdfog.render import DEFAULT_TOLERANCE

    lines = [
        "## Every stage at the default tolerance: today's renderer and this one, against a 4096-step march",
        "",
        f"- today: the baseline tree {tree}'s `render` default, in a subprocess; this tree: the same call "
        f"(`choose_quadrature`, then `render_frame` with the lights below the tolerance left out, a warm-up "
        f"dispatch first); in turn, {ACCURACY_ROUNDS} rounds in one run (the best of each) where the frame "
        f"is at most 600x400 x 3 lights, else one; ~: the probe pixels said the frame would take over "
        f"{FRAME_BUDGET:.0f} s, so a band of rows through the middle was timed and scaled to the frame, and the "
        f"pixels scored were rendered on their own (a pixel's value does not depend on the others)",
        f"- errors: per pixel the largest difference over R, G, B of the display values (sRGB, 8-bit steps, "
        f"the radiance clipped at DISPLAY_CLIP, as the tolerance is stated) from a {FINE_STEPS}-step march, "
        f"on the pixels scored (grid: every n-th row and m-th column, n x m; the march costs about pixels x "
        f"lights x {FINE_STEPS}, so the larger frames and light counts are scored on sparser grids); "
        f"over: pixels above the tolerance, {DEFAULT_TOLERANCE}/255",
        "",
        "| stage | size | grid | pixels scored | rounds | today s | today CPU s | this s | this CPU s | speed-up (wall) "
        "| speed-up (CPU) | today max | today 99.9% | today over | this max | this 99.9% | this over | this worst pixel |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        a, b = r["today_err"], r["after_err"]
        ta, tb = "~" if r["today_scaled"] else "", "~" if r["after_scaled"] else ""
        lines.append(f"| {r['label']} | {r['size']} | {r['stride'][0]} x {r['stride'][1]} | {r['scored']} | {r['rounds']} | {ta}{r['today']:.2f} | {ta}{r['today_cpu']:.2f} "
                     f"| {tb}{r['after']:.2f} | {tb}{r['after_cpu']:.2f} | {r['today'] / r['after']:.2f}x "
                     f"| {r['today_cpu'] / r['after_cpu']:.2f}x | {a['max']:.4f} | {a['p999']:.4f} | {a['over']} "
                     f"| {b['max']:.4f} | {b['p999']:.4f} | {b['over']} | {b['worst']} |")
    lines += ["", "Quadratures: " + "; ".join(f"{r['label']}: today {r['today_q']}, this {r['after_q']}" for r in rows)]
    if preview:
        f = lambda v: "-" if v is None else f"{v:.2f}"
        lines += ["", f"### Time to the first image and to the tolerance: `render --preview` and the draw page, "
                      f"the street ({preview['size']})", "",
                  "- each from the launch of a fresh process, this tree and today's in turn; `render --preview`: "
                  "when it said it wrote the coarse frame (a ray per 4 x 4 pixels) and the frame at the tolerance "
                  "(in brackets the progressive render's own times, from its start after the set-up); the draw page: "
                  "its URL printed, then the first 200 of `scene.png?quality=preview` and `?quality=fine` (polled "
                  "every 0.05 s, times from the URL); CPU s: the process's (and its children's: the draw page's "
                  "GL worker) user + system seconds since its launch, read at that moment; load: the 1-minute "
                  "load average at the launch", "",
                  "| tree | round | load | render --preview: coarse s | CPU s | full s | CPU s | draw: load | URL s "
                  "| CPU s | preview s (after URL) | CPU s | fine s (after URL) | CPU s |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for p in preview["rounds"]:
            c, u = p["cli_coarse"], p["cli_full"]
            lines.append(f"| {p['side']} | {p['round']} | {f(p['load'])} | {f(c[0])} ({f(c[1])}) | {f(c[2])} "
                         f"| {f(u[0])} ({f(u[1])}) | {f(u[2])} | {f(p['draw_load'])} | {f(p['draw_url'])} "
                         f"| {f(p['draw_url_cpu'])} | {f(p['draw_preview'][0])} | {f(p['draw_preview'][1])} "
                         f"| {f(p['draw_fine'][0])} | {f(p['draw_fine'][1])} |")
    return lines + [""]


def table(rows, closed, street, tree, info, command) -> str:
    lines = [
        f"<!-- {command} -->",
        "## usdfog render speed: the quadrature to a tolerance against the fixed 400-step march",
        "",
        f"- GL_RENDERER: `{info['GL_RENDERER']}`; GL_VERSION: `{info['GL_VERSION']}`",
        f"- CPUs: {os.cpu_count()}; {platform.machine()}, {platform.system()} {platform.release()}; "
        f"Python {platform.python_version()}; other processes (two other engineers' work) shared the machine",
        f"- before: {'the baseline tree ' + str(tree) if tree else 'this tree'}'s `render_pixels` at 400 steps "
        f"(the default before), in a subprocess in the same run; ~: timed on a band of rows and scaled to the "
        f"frame (its error columns then empty); refused: the baseline's llvmpipe loop limit (lights x 464 "
        f"iterations over 65535)",
        "- after: this tree at the default tolerance (0.03/255): `choose_quadrature` (choose s) then "
        "`render_frame` with the lights below the tolerance left out (render s); ~: the probe pixels said "
        f"the frame would take over {AFTER_BUDGET:.0f} s, so a band of rows through the middle was timed and "
        "scaled to the frame, and the errors are the band's; ways: how many lights took the closed form, the "
        "quadrature without visibility, the visibility scan, or were culled",
        f"- errors: per-pixel max-over-RGB relative error against `usdfog.analytic.airlight` (pixels whose ray "
        f"passes >= {EXCLUDE} from every light; a random subset where pixels x lights exceed "
        f"{REFERENCE_BUDGET:.0e}); fine: the largest absolute difference from a {FINE_STEPS}-step "
        f"march over {PROBE} of those pixels, relative to the largest value there",
        "",
        "| size | lights | shadows | before s | before CPU s | after choose s | after render s | after CPU s | speed-up (wall) | speed-up (CPU) | quadrature | ways | batches "
        "| rel err median | rel err max | before rel err max | fine err | before fine err |",
        "|---|---:|:---:|---:|---:|---:|---:|---:|---:|---:|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        b = r["before"]
        mark = "~" if r["scaled"] else ""
        if "error" in b:
            before, before_cpu, speed, speed_cpu = "refused", "-", "-", "-"
        else:
            before = ("~" if b["scaled"] else "") + f"{b['seconds']:.2f}"
            before_cpu = ("~" if b["scaled"] else "") + f"{b['cpu']:.2f}"
            speed = f"{b['seconds'] / (r['choose'] + r['seconds']):.1f}x"
            speed_cpu = f"{b['cpu'] / r['cpu']:.1f}x"
        q = r["quadrature"]
        lines.append(f"| {r['size']} | {r['lights']} | {'on' if r['shadows'] else 'off'} | {before} | {before_cpu} "
                     f"| {r['choose']:.2f} | {mark}{r['seconds']:.2f} | {mark}{r['cpu']:.2f} | {speed} | {speed_cpu} "
                     f"| {q.panels}x{q.order} GL, scan {q.scan if r['shadows'] else '-'} "
                     f"| {_describe_methods(r['methods'])} "
                     f"| {r['batches']} | {r['rel_median']:.1e} | {r['rel_max']:.1e} "
                     f"| {r.get('before_rel_max', float('nan')):.1e} | {r['err_fine']:.1e} "
                     f"| {r.get('before_err_fine', float('nan')):.1e} |")
    if closed:
        lines += [
            "",
            "### Closed form against quadrature (the shadows-off stages, 600x400)",
            "",
            "The closed form (shaders/airlight.glsl) takes a light only where it is exact: an isotropic sphere "
            "light in the fog that nothing shadows there, and through whose sphere (radius 0.01 here) no pixel's "
            "ray passes (the quadrature treats those rays as grazing the sphere, as the fits' march does). "
            "The third way gives it every such light regardless, to time it; rays that pass that close are "
            f"not scored (>= {EXCLUDE}).",
            "",
            "| lights | way | choose s | render s | CPU s | quadrature | ways | rel err median | rel err max |",
            "|---:|---|---:|---:|---:|---|---|---:|---:|",
        ]
        for c in closed:
            mark = "~" if c["scaled"] else ""
            lines.append(f"| {c['lights']} | {c['way']} | {c['choose']:.2f} | {mark}{c['seconds']:.2f} | {mark}{c['cpu']:.2f} "
                         f"| {'-' if c['methods'].endswith(' closed form') and ',' not in c['methods'] else str(c['quadrature'].panels) + 'x' + str(c['quadrature'].order) + ' GL'} | {c['methods']} "
                         f"| {c['rel_median']:.1e} | {c['rel_max']:.1e} |")
    if street:
        s = street
        rounds = "; ".join(f"round {k + 1}: before {r['before']:.2f} s ({r['before_cpu']:.2f} CPU s), after "
                           f"{r['after']:.2f} s ({r['after_cpu']:.2f} CPU s), {r['before'] / r['after']:.1f}x wall, "
                           f"{r['before_cpu'] / r['after_cpu']:.1f}x CPU" for k, r in enumerate(s["rounds"]))
        lines += [
            "",
            f"### The street example (examples/street_lamps, {s['size']}, 3 shadowed lamps)",
            "",
            f"- before (400 steps) and after (default tolerance, {s['quadrature']}, the last doubling changed the "
            f"probe {s['change']:.2g}/255; choice included), in turn: {rounds}",
            f"- best of each: before {s['before']:.2f} s ({s['before_cpu']:.2f} CPU s), after {s['after']:.2f} s "
            f"({s['after_cpu']:.2f} CPU s): **{s['before'] / s['after']:.1f}x** wall, "
            f"**{s['before_cpu'] / s['after_cpu']:.1f}x** CPU",
            f"- against a {FINE_STEPS}-step march on every {STREET_STRIDE}rd row and column ({s['fine_seconds']:.0f} s): "
            f"max abs error before {s['err_before']:.4g}, after {s['err_after']:.4g}; RMS before {s['rms_before']:.3g}, "
            f"after {s['rms_after']:.3g} (largest value {s['peak']:.3g})",
        ]
        if "4k" in s:
            lines.append(f"- 4096x2160 at the default tolerance: {s['4k']:.1f} s ({s['4k_quadrature']}, {s['4k_tiles']} tiles)")
        lines.append(f"- {MANY[0]} lamps in the street's fog, {MANY[1]}x{MANY[2]}: {s['200']:.1f} s ({s['200_batches']} light batches, "
                     f"{s['200_quadrature']}, finite: {s['200_finite']}); before: refused (200 x 464 loop "
                     "iterations exceed llvmpipe's 65535)")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="600x400, 1 and 3 lights, no 4096x2160")
    parser.add_argument("--baseline", type=Path, help="a checkout of the commit to compare with")
    parser.add_argument("--out", type=Path, help="also write the markdown to this file")
    parser.add_argument("--no-street", action="store_true")
    parser.add_argument("--lights", default=",".join(map(str, LIGHT_COUNTS)), help="light counts of part 1")
    parser.add_argument("--big-lights", type=int, default=BIG_LIGHTS, help="largest light count run at 2048x1080")
    parser.add_argument("--accuracy", action="store_true", help="only part 0: today's default against this "
                        "tree's (needs --baseline), both against a 4096-step march, and the preview's times")
    parser.add_argument("--references", type=Path, help="keep the 4096-step references in this folder")
    parser.add_argument("--only", action="append", default=[], help="with --accuracy: only the rows whose label "
                        "and size (\"street (examples/street_lamps) 600x400\") contain this (repeatable)")
    parser.add_argument("--references-only", action="store_true", help="with --accuracy and --references: "
                        "compute the missing 4096-step references into the folder, and stop")
    parser.add_argument("--no-preview", action="store_true", help="with --accuracy: no preview timing")
    parser.add_argument("--preview-error", action="store_true", help="only the coarse frame's error against the "
                        "final one on the street, per coarse pass")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    from usdfog import gl
    log = lambda text: print(text, file=sys.stderr, flush=True)
    resolutions = RESOLUTIONS[:1] if args.quick else RESOLUTIONS
    counts = LIGHT_COUNTS[:2] if args.quick else tuple(int(c) for c in args.lights.split(","))
    globals()["BIG_LIGHTS"] = args.big_lights
    if args.preview_error:
        text = "\n".join(preview_error(log))
        print(text, end="")
        if args.out:
            args.out.write_text(text)
        return 0
    if args.accuracy:
        with tempfile.TemporaryDirectory(prefix="usdfog-bench-") as tmp:
            rows = part0(Path(tmp), args.baseline, log, args.references, quick=args.quick, only=args.only,
                         references_only=args.references_only)
        if args.references_only:
            return 0
        preview = None if args.no_preview else preview_timing(log, args.baseline)
        command = "python benchmarks/render_speed.py " + " ".join(argv if argv is not None else sys.argv[1:])
        info = gl.default_context().info
        text = "\n".join([f"<!-- {command} -->",
                          f"- GL_RENDERER: `{info['GL_RENDERER']}`; CPUs: {os.cpu_count()}; other engineers' work "
                          "shared the machine", ""] + accuracy_table(rows, preview, args.baseline))
        print(text, end="")
        if args.out:
            args.out.write_text(text)
        return 0
    with tempfile.TemporaryDirectory(prefix="usdfog-bench-") as tmp:
        rows = part1(Path(tmp), args.baseline, resolutions, counts, log)
        closed = closed_form_rows(Path(tmp), counts, log)
        street = None if args.no_street else part2(Path(tmp), args.baseline, log, big=not args.quick)
    command = "python benchmarks/render_speed.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = table(rows, closed, street, args.baseline, gl.default_context().info, command)
    print(text, end="")
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
