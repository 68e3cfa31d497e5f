"""Render speed and accuracy of usdfog's ray caster against the closed-form airlight.

    python benchmarks/render_speed.py [--quick] [--out FILE.md]

For full-frame renders (600x600; 200x200 with --quick) of a camera inside a homogeneous fog box lit
by 1, 2 or 4 small sphere lights, it times `Renderer(...)` (G-buffer, shadow maps, shader builds)
and `Renderer.render()` (median of 3 after one warm-up render), and compares every frame with the
exact single-scattering reference of `usdfog.analytic.airlight`. See benchmarks/README.md for what
each column means. The table (markdown) goes to stdout and, with --out, to a file; progress goes
to stderr.

The scene is chosen so that the reference is exact for every row:
- the camera sits inside the box (the march and the reference both start at t = 0), ambient is 0
  and nothing is in view, so a pixel's radiance is only the lights' in-scattering;
- the lights are (nearly) points inside the box: the renderer's light-path transmittance is then
  exp(-sigma_t d), as in the closed form. Pixels whose ray passes within EXCLUDE of a light are
  left out of the error statistics, because the renderer clamps a ray's distance from a light at
  max(radius, near_field) while the closed form diverges there;
- the shadows-on rows add a Cube behind the camera (+Z, out of view). Its shadows fall on z > 5.5
  where no camera ray goes (they all have z <= 0), so the shadow maps are built and looked up at
  every march sample, yet the exact answer is unchanged: the error columns show only shadow-map
  artefacts (and the march's own error).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import usdfog
from usdfog import camera as cam
from usdfog import gl
from usdfog.analytic import airlight
from usdfog.render import Renderer, RenderOptions
from usdfog.usd.read import read_scene

BOX_MIN, BOX_MAX = (-10.0, -10.0, -10.0), (10.0, 10.0, 10.0)
SIGMA_T, ALBEDO, AMBIENT = 0.15, 0.85, 0.0
EXCLUDE = 0.1           # pixels whose ray passes closer than this to a light are not scored
REPEATS = 3             # timed renders per row, after one warm-up render

# (position, colour, intensity): in front of the camera at different depths and offsets, all in
# frame (|x|, |y| < 0.9 |z| for focal 20 over a 36 aperture) and inside the box.
LIGHTS = [
    ((0.8, 0.5, -4.0), (1.0, 0.85, 0.6), 400.0),
    ((-2.0, -1.0, -6.5), (0.4, 0.6, 1.0), 500.0),
    ((2.5, -1.8, -8.0), (0.5, 1.0, 0.45), 600.0),
    ((-1.2, 2.2, -3.0), (1.0, 0.4, 0.8), 300.0),
]
OCCLUDER = ((0.0, 0.0, 6.0), 1.0)   # Cube centre and size: behind the camera, out of view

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
        float verticalAperture = 36
        token projection = "perspective"
    }}

    def Volume "Fog" (
        prepend apiSchemas = ["FogMediumAPI"]
    )
    {{
        float3[] extent = [{box_min}, {box_max}]
        float usdfog:extinction = {sigma_t}
        float usdfog:albedo = {albedo}
        float usdfog:ambient = {ambient}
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
    {{
        double size = {size}
        color3f[] primvars:displayColor = [(0.5, 0.5, 0.5)]
        double3 xformOp:translate = {position}
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }}
"""


def write_stage(folder: Path, light_count: int, occluder: bool) -> Path:
    lights = "".join(LIGHT.format(index=i, position=p, color=c, intensity=s)
                     for i, (p, c, s) in enumerate(LIGHTS[:light_count]))
    cube = CUBE.format(position=OCCLUDER[0], size=OCCLUDER[1]) if occluder else ""
    text = STAGE.format(box_min=BOX_MIN, box_max=BOX_MAX, sigma_t=SIGMA_T, albedo=ALBEDO,
                        ambient=AMBIENT, lights=lights, occluder=cube)
    path = folder / f"fog_{light_count}lights{'_occluder' if occluder else ''}.usda"
    path.write_text(text)
    return path


# -- what is measured ---------------------------------------------------------------------------------

RENDER_SOURCES = ("render.py", "camera.py", "gl.py", "scene.py", "analytic.py", "usd/read.py", "usd/stage.py")


def code_version() -> tuple[str, str]:
    """(git commit, "+dirty" when the rendering sources differ from it; sha256 prefix of those sources).

    The rendering sources are RENDER_SOURCES and the shaders. The shaders are read when a Renderer
    is built, so an edit during a run changes later rows; main() compares before and after.
    """
    package = Path(usdfog.__file__).resolve().parent
    shaders = Path(str(gl.shader_dir()))
    files = [package / name for name in RENDER_SOURCES] + sorted(shaders.glob("*.glsl"))
    digest = hashlib.sha256()
    for f in files:
        if f.exists():
            digest.update(f.name.encode() + b"\0" + f.read_bytes())
    try:
        paths = [str(f) for f in files]
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=package, capture_output=True,
                                text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", *paths, str(shaders)], cwd=package,
                               capture_output=True, text=True, check=True).stdout.strip()
        commit += "+dirty" if dirty else ""
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    return commit, digest.hexdigest()[:12]


# -- the analytic reference ------------------------------------------------------------------------

def pixel_rays(scene, width, height):
    """Origins and unit directions through every pixel centre, in render() order (row-major, y down)."""
    ys, xs = np.mgrid[0:height, 0:width]
    centres = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1)
    return cam.primary_rays(scene.camera, width, height, centres)


def box_exit(medium, origins, dirs):
    """Ray parameter where each ray (origin inside the box) leaves it."""
    m = medium.box_from_world
    ob = origins @ m[:3, :3].T + m[:3, 3]
    db = dirs @ m[:3, :3].T
    with np.errstate(divide="ignore"):
        inv = 1.0 / db
    t0, t1 = (medium.box_min - ob) * inv, (medium.box_max - ob) * inv
    enter = np.minimum(t0, t1).max(axis=1)
    exit_ = np.maximum(t0, t1).min(axis=1)
    if (enter > 0).any() or (exit_ <= 0).any():
        raise SystemExit("benchmark scene: the camera must be inside the fog box")
    return exit_


def reference(scene, width, height):
    """Exact radiance (N, 3), and the mask of pixels whose ray passes >= EXCLUDE from every light."""
    medium = scene.medium
    o, d = pixel_rays(scene, width, height)
    t_exit = box_exit(medium, o, d)
    zeros = np.zeros(len(o))
    L = np.zeros((len(o), 3))
    far_enough = np.ones(len(o), dtype=bool)
    for light in scene.lights:
        L += airlight(medium.extinction, medium.albedo, light.radiant_intensity, o, d, light.position,
                      zeros, t_exit)
        # Distance from the light to the segment o + t d, t in [0, t_exit].
        t = np.clip(np.einsum("ij,ij->i", light.position - o, d), 0.0, t_exit)
        far_enough &= np.linalg.norm(o + t[:, None] * d - light.position, axis=1) >= EXCLUDE
    L += medium.albedo * medium.ambient * (1.0 - np.exp(-medium.extinction * t_exit))[:, None]
    return L, far_enough


def check_reference(scene, width, height, samples=200_000):
    """Guard against a wrong reference: the closed form against dense float64 quadrature on a few rays.

    Midpoints equally spaced in the angle seen from the light (t = b + h tan theta) make dt/d^2
    constant, so the 1/d^2 peak needs no special care; 2e5 of them are far below 1e-6 relative.
    """
    medium = scene.medium
    o, d = pixel_rays(scene, width, height)
    pick = np.linspace(0, len(o) - 1, 7).astype(int)
    o, d = o[pick], d[pick]
    t_exit = box_exit(medium, o, d)
    ref, _ = reference(scene, width, height)
    ref = ref[pick]
    s_t, rho = medium.extinction, medium.albedo
    quad = np.zeros_like(ref)
    for light in scene.lights:
        p = light.position
        for k in range(len(o)):
            b = (p - o[k]) @ d[k]
            h = np.linalg.norm(o[k] + b * d[k] - p)
            ta, tb = np.arctan((0.0 - b) / h), np.arctan((t_exit[k] - b) / h)
            dth = (tb - ta) / samples
            theta = ta + (np.arange(samples) + 0.5) * dth
            t = b + h * np.tan(theta)
            dist = np.linalg.norm(o[k] + t[:, None] * d[k] - p, axis=1)
            integral = np.exp(-s_t * (t + dist)).sum() * dth / h
            quad[k] += rho * s_t / (4 * np.pi) * light.radiant_intensity * integral
    worst = float(np.max(np.abs(quad - ref) / ref))
    if worst > 1e-5:
        raise SystemExit(f"analytic reference disagrees with quadrature (relative {worst:.2e})")
    return worst


def relative_errors(image, ref, mask):
    """Per pixel: the largest relative error over the three channels, for the scored pixels."""
    img = image.reshape(-1, 3).astype(np.float64)
    rel = (np.abs(img - ref) / ref).max(axis=1)
    return rel[mask]


# -- timing --------------------------------------------------------------------------------------------

def cpu_sample():
    """(this process's CPU seconds, all threads; machine busy and total seconds, None off Linux)."""
    t = os.times()
    try:
        with open("/proc/stat") as f:
            jiffies = [int(v) for v in f.readline().split()[1:9]]  # user nice system idle iowait irq softirq steal
        hz = os.sysconf("SC_CLK_TCK")
        busy, total = (sum(jiffies) - jiffies[3] - jiffies[4]) / hz, sum(jiffies) / hz
    except (OSError, IndexError, ValueError):
        busy = total = None
    return t.user + t.system, busy, total


def run_row(scene, width, height, steps, shadows, ref, mask):
    ctx = gl.default_context()
    ctx.finish()
    started = time.perf_counter()
    renderer = Renderer(scene, width, height, RenderOptions(steps=steps, shadows=shadows), ctx=ctx)
    ctx.finish()                       # GL is asynchronous: wait for the G-buffer and shadow passes
    build = time.perf_counter() - started
    try:
        if shadows and getattr(renderer, "_shadowed", True) is False:
            raise SystemExit("benchmark scene: shadows were asked for but no shadow maps were built")
        started = time.perf_counter()
        renderer.render()              # warm-up: first dispatch (llvmpipe JITs the shader here)
        first = time.perf_counter() - started
        times = []
        cpu0, busy0, total0 = cpu_sample()
        for _ in range(REPEATS):
            started = time.perf_counter()
            image = renderer.render()  # returns after reading the radiance back: synchronous
            times.append(time.perf_counter() - started)
        cpu1, busy1, total1 = cpu_sample()
    finally:
        renderer.release()
    rel = relative_errors(image, ref, mask)
    # The share of the machine that other processes kept busy while this row's renders ran.
    others = (None if busy0 is None or total1 <= total0
              else 100.0 * max(0.0, (busy1 - busy0) - (cpu1 - cpu0)) / (total1 - total0))
    return dict(build=build, first=first, median=statistics.median(times), lo=min(times), hi=max(times),
                cpu=(cpu1 - cpu0) / REPEATS, others=others,
                rel_median=float(np.median(rel)), rel_p99=float(np.percentile(rel, 99)),
                rel_max=float(rel.max()), scored=int(mask.sum()))


def fmt_s(seconds: float) -> str:
    return f"{seconds:.3f}" if seconds < 10 else f"{seconds:.2f}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="steps 100, 1 light, 200x200 only (smoke check)")
    parser.add_argument("--out", type=Path, help="also write the markdown table to this file")
    args = parser.parse_args(argv)

    if args.quick:
        width = height = 200
        step_list, light_list = [100], [1]
    else:
        width = height = 600
        step_list, light_list = [100, 200, 400], [1, 2, 4]

    ctx = gl.default_context()        # context creation (~0.5 s over EGL) is not part of any row
    version = code_version()
    rows = []
    with tempfile.TemporaryDirectory(prefix="usdfog-bench-") as tmp:
        for light_count in light_list:
            scenes = {shadows: read_scene(write_stage(Path(tmp), light_count, occluder=shadows))
                      for shadows in (False, True)}
            ref, mask = reference(scenes[False], width, height)
            ref_on, mask_on = reference(scenes[True], width, height)
            assert np.array_equal(mask, mask_on) and np.allclose(ref, ref_on, rtol=1e-12, atol=0)
            quad = check_reference(scenes[False], width, height)
            print(f"{light_count} light(s): reference checked against quadrature (max rel {quad:.1e}), "
                  f"{mask.sum()}/{mask.size} pixels scored", file=sys.stderr)
            for steps in step_list:
                for shadows in (False, True):
                    r = run_row(scenes[shadows], width, height, steps, shadows, ref, mask)
                    r.update(steps=steps, lights=light_count, shadows=shadows)
                    rows.append(r)
                    print(f"  steps {steps:3d} shadows {'on ' if shadows else 'off'}: build {r['build']:.3f} s, "
                          f"render {r['median']:.3f} s, rel err median {r['rel_median']:.2e} "
                          f"p99 {r['rel_p99']:.2e} max {r['rel_max']:.2e}, CPU {r['cpu']:.3f} s, "
                          f"others {r['others'] or 0:.0f}%", file=sys.stderr, flush=True)

    info = ctx.info
    changed = code_version()[1] != version[1]   # the sources, not HEAD (a commit of docs moves HEAD)
    if changed:
        print("WARNING: usdfog's rendering sources changed during the run; rows may mix versions", file=sys.stderr)
    lines = [
        f"## usdfog render speed ({width}x{height}{', --quick' if args.quick else ''})",
        "",
        f"- GL_RENDERER: `{info['GL_RENDERER']}`; GL_VERSION: `{info['GL_VERSION']}`",
        f"- CPUs: {os.cpu_count()} (`os.cpu_count()`); {platform.machine()}, {platform.system()} "
        f"{platform.release()}; Python {platform.python_version()}",
        f"- code: git `{version[0]}`, rendering sources (usdfog render/camera/gl/scene/analytic/usd, "
        f"shaders) sha256 `{version[1]}`"
        + (" (**changed during the run: rows may mix versions**)" if changed else ""),
        f"- scene: camera at the origin inside a fog box {BOX_MIN}..{BOX_MAX}, sigma_t {SIGMA_T}, "
        f"albedo {ALBEDO}, ambient {AMBIENT}; point-like SphereLights (radius 0.01, normalize); "
        f"shadows-on rows add a Cube behind the camera that shadows no camera ray",
        f"- render: median of {REPEATS} `render()` calls after one warm-up; build: `Renderer(...)` "
        f"plus `ctx.finish()`; errors: per-pixel max-over-RGB relative error against "
        f"`usdfog.analytic.airlight`, over the pixels whose ray passes >= {EXCLUDE} from every light",
        "",
        "| steps | lights | shadows | build s | first render s | render s (median) | min-max s "
        "| ns / (px·step·light) | CPU s / render | others' CPU % | scored px | rel err median | rel err p99 | rel err max |",
        "|---:|---:|:---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        per = r["median"] / (width * height * r["steps"] * r["lights"]) * 1e9
        others = "n/a" if r["others"] is None else f"{r['others']:.0f}"
        lines.append(
            f"| {r['steps']} | {r['lights']} | {'on' if r['shadows'] else 'off'} | {fmt_s(r['build'])} "
            f"| {fmt_s(r['first'])} | {fmt_s(r['median'])} | {fmt_s(r['lo'])}-{fmt_s(r['hi'])} | {per:.2f} "
            f"| {fmt_s(r['cpu'])} | {others} | {r['scored']} "
            f"| {r['rel_median']:.2e} | {r['rel_p99']:.2e} | {r['rel_max']:.2e} |")
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
