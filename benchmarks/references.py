"""8-bit and JPEG references: six scene families that no other suite contains, each with known truth,
fitted from the schema fallbacks with the defaults, on EXR, 8-bit PNG and JPEG targets.

    python benchmarks/references.py [--seeds 10] [--first-seed 0] [--families f1,f2] [--formats exr,png,jpeg75,jpeg95]
                                    [--compare jpeg85] [--residual] [--jobs 2] [--json RECORDS] [--out benchmarks/results/references.md]
                                    [--cases DIR]     # each case built once there, reused by later runs
    python benchmarks/references.py --from-json RECORDS [RECORDS ...]      # the report of saved runs, merged
    python benchmarks/references.py --from-json AFTER ... --before BEFORE ...   # two runs' reports side by side

Families (FAMILIES; every case drawn fresh from its own seed, salted apart from the stability
suite's draws in scenes.py, on a scene of its own):

- coloured-lamps: three SphereLights of saturated colours (HSV saturation 0.6-0.95) in fog.
- outside-fog: the camera and one of three lamps outside the fog box (the box starts 6-9 units ahead).
- eight-lamps-three-fitted: eight lamps, `usdfog:fit:lights` names three; the other five are at their
  true values on the stage.
- thin-fog: fog of optical depth about 0.02 across what the frame shows (albedo undetermined there).
- centimetre-dense: metersPerUnit 0.01, the scene in centimetres, fog of optical depth 2-4 across it.
- spot-rect-dome: a spot (SphereLight + ShapingAPI), a RectLight and a uniform DomeLight.

Each case renders its truth once with `usdfog render`'s renderer at the default tolerance (so the
fit's fixed-step trials never reproduce its quadrature), writes the target in every format asked
(`exr`: linear float; `png`: 8-bit display; `jpegQ`: 8-bit JPEG of quality Q, 4:2:0, through
OpenImageIO as `usdfog render -o x.jpg` writes it), and fits each with `run_fit` from the stage as
a user leaves it: no `usdfog:` value on the fog (the schema's fallbacks), every fitted lamp white at
one intensity. Reported per family and format: status, the largest relative error, and the errors
over their reported sigma (z), for every parameter the fit reports determined and not conditional
(a conditional value's sigma is for the held value it names, not the truth's: those are counted
apart, with their errors against the truth).

`--compare jpegQ[,jpegQ...]` fits those formats twice, with the JPEG error model and with the earlier
white-noise pre-filter (`FitOptions.jpeg_model = "filter"`), in turn on the same targets in one process,
and reports both medians of the error and of the fit time side by side; with `--residual`, "old" is
today's residuals (the pre-filtered samples) and "new" the JPEG's own domain (`FitOptions.jpeg_residual
= "ycbcr"`, both with the block model).
"""

from __future__ import annotations

import argparse
import colorsys
import concurrent.futures
import dataclasses
import json
import math
import multiprocessing
import os
import pathlib
import platform
import sys
import tempfile
import time

import numpy as np

WIDTH, HEIGHT = 256, 160
SALT = 0x19E5              # kept apart from scenes.py's draws (seeded by the family name's letters)
FORMATS = ("exr", "png", "jpeg75", "jpeg95")

HEADER = """#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = {mpu}
    upAxis = "Y"
)
"""


@dataclasses.dataclass(frozen=True)
class Lamp:
    """A light of the case: its prim text (without intensity and colour), the truth's emission, and
    whether the fit fits it."""

    name: str
    kind: str                   # SphereLight, RectLight, DomeLight
    body: str                   # the prim's other attributes (usda text)
    intensity: float
    color: tuple[float, float, float]
    fitted: bool = True
    position: tuple[float, float, float] | None = None
    glow: float = 0.0           # glow pattern radius in pixels (0: none)


@dataclasses.dataclass(frozen=True)
class Case:
    family: str
    seed: int
    mpu: float
    scale: float                # scene units per metre-sized unit of the layout
    extinction: float
    albedo: float
    ambient: float
    fog_box: tuple[tuple[float, float, float], tuple[float, float, float]]
    lamps: tuple[Lamp, ...]
    fog_lines: tuple[tuple[tuple[float, float], tuple[float, float]], ...]
    start_intensity: float


def _pale(rng) -> tuple[float, float, float]:
    c = rng.uniform(0.35, 1.0, 3)
    return tuple(float(v) for v in c / c.max())


def _saturated(rng) -> tuple[float, float, float]:
    r, g, b = colorsys.hsv_to_rgb(float(rng.uniform()), float(rng.uniform(0.6, 0.95)), 1.0)
    return (float(r), float(g), float(b))


def _sphere(name, position, intensity, color, fitted=True, radius=0.05, glow=16.0, extra="", scale=1.0):
    pos = tuple(float(scale * p) for p in position)
    body = (f"        float inputs:radius = {radius * scale!r}\n        bool inputs:normalize = 1\n{extra}"
            f"        double3 xformOp:translate = {pos}\n")
    return Lamp(name, "SphereLight", body, float(intensity), color, fitted, pos, glow)


def _aim(direction) -> tuple[float, float, float]:
    """rotateXYZ (degrees) turning -Z onto `direction` (as scenes.aim)."""
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    theta = math.asin(float(np.clip(d[1], -1, 1)))
    psi = math.atan2(-float(d[0]), -float(d[2]))
    return (math.degrees(theta), math.degrees(psi), 0.0)


FOG_LINES = (((0.04, 0.93), (0.96, 0.93)),       # across the lit ground near the camera
             ((0.30, 0.99), (0.58, 0.60)),       # from the ground up to the far boxes
             ((0.50, 0.99), (0.50, 0.62)),       # the ground into the depth
             ((0.04, 0.08), (0.96, 0.08)))       # the sky: the ambient glow


def _lamp_row(rng, count, y=(0.1, 0.9), z=(-6.0, -11.0), half=5.0):
    xs = np.sort(rng.uniform(-half, half, count))
    if count > 1:      # at least 1.4 units apart, so that their glow patterns do not overlap much
        xs = np.linspace(-half, half, count) + rng.uniform(-0.3, 0.3, count)
    return [(float(x), float(rng.uniform(*sorted(y))), float(rng.uniform(*sorted(z)))) for x in xs]


def draw(family: str, seed: int) -> Case:
    """The case `seed` of `family`: its truth, its lamps and its patterns."""
    rng = np.random.default_rng([SALT, seed, sum(map(ord, family))])
    sigma = float(np.exp(rng.uniform(np.log(0.05), np.log(0.14))))
    albedo, ambient = float(rng.uniform(0.5, 0.95)), float(rng.uniform(0.02, 0.08))
    box = ((-30.0, -2.0, -40.0), (30.0, 12.0, 5.0))
    mpu, scale, start = 1.0, 1.0, 400.0
    fog = FOG_LINES
    if family == "coloured-lamps":
        lamps = [_sphere(f"Lamp{k}", p, rng.uniform(250, 700), _saturated(rng))
                 for k, p in enumerate(_lamp_row(rng, 3, half=4.0))]
    elif family == "outside-fog":
        near = float(rng.uniform(6.0, 9.0))
        box = ((-30.0, -2.0, -40.0), (30.0, 12.0, -near))
        inside = _lamp_row(rng, 2, z=(-near - 3.0, -near - 7.0), half=3.5)
        outside = (float(rng.uniform(-1.5, 1.5)), float(rng.uniform(0.2, 0.8)), float(rng.uniform(-near + 1.5, -2.5)))
        lamps = [_sphere(f"Lamp{k}", p, rng.uniform(300, 800), _pale(rng)) for k, p in enumerate(inside)]
        lamps.append(_sphere("Porch", outside, rng.uniform(60, 160), _pale(rng), glow=0.0))
    elif family == "eight-lamps-three-fitted":
        positions = _lamp_row(rng, 8, half=6.0)
        fitted = set(rng.choice(8, 3, replace=False).tolist())
        lamps = [_sphere(f"Lamp{k}", p, rng.uniform(150, 500), _pale(rng), fitted=k in fitted,
                         glow=9.0 if k in fitted else 0.0) for k, p in enumerate(positions)]
    elif family == "thin-fog":
        # Optical depth about 0.02 across the frame: the view reaches the box's far end, 42 units off.
        sigma = float(0.02 / 42.0 * np.exp(rng.uniform(np.log(0.7), np.log(1.4))))
        albedo, ambient = float(rng.uniform(0.5, 0.9)), float(rng.uniform(1.0, 3.0))
        lamps = [_sphere(f"Lamp{k}", p, rng.uniform(1500, 4000), _pale(rng))
                 for k, p in enumerate(_lamp_row(rng, 3, half=4.0))]
        start = 2000.0
    elif family == "centimetre-dense":
        mpu, scale = 0.01, 100.0
        depth = float(rng.uniform(2.0, 4.0))               # optical depths across 20 m of fog
        sigma = depth / 2000.0                             # per centimetre
        ambient = float(rng.uniform(0.01, 0.04))
        box = tuple(tuple(scale * c for c in corner) for corner in ((-30.0, -2.0, -20.0), (30.0, 12.0, 5.0)))
        lamps = [_sphere(f"Lamp{k}", p, 1e4 * rng.uniform(300, 800), _pale(rng), scale=scale)
                 for k, p in enumerate(_lamp_row(rng, 3, z=(-4.0, -7.0), half=3.5))]
        start = 4e6
    elif family == "spot-rect-dome":
        spot = (float(rng.uniform(-3.5, -1.5)), float(rng.uniform(1.5, 2.5)), float(rng.uniform(-9.0, -7.0)))
        floor = (spot[0] + rng.uniform(-0.5, 0.5), -1.6, spot[2] - rng.uniform(0.0, 1.0))
        cone = float(rng.uniform(30.0, 45.0))
        spot_extra = (f"        float inputs:shaping:cone:angle = {cone!r}\n"
                      f"        float inputs:shaping:cone:softness = {float(rng.uniform(0.1, 0.4))!r}\n"
                      f"        float3 xformOp:rotateXYZ = {_aim(np.subtract(floor, spot))}\n")
        rect = (float(rng.uniform(1.5, 3.5)), float(rng.uniform(0.5, 1.5)), float(rng.uniform(-8.0, -6.0)))
        rect_body = (f"        float inputs:width = {float(rng.uniform(0.6, 1.2))!r}\n"
                     f"        float inputs:height = {float(rng.uniform(0.3, 0.6))!r}\n"
                     "        bool inputs:normalize = 1\n"
                     f"        double3 xformOp:translate = {rect}\n"
                     f"        float3 xformOp:rotateXYZ = {_aim((-0.3 * rect[0], -0.6, 1.0))}\n")
        dome_color = _pale(rng)
        lamps = [_sphere("Spot", spot, rng.uniform(1500, 3500), _pale(rng), extra=spot_extra, glow=14.0),
                 Lamp("Panel", "RectLight", rect_body, float(rng.uniform(30, 80)), _pale(rng), True, rect, 14.0),
                 Lamp("Sky", "DomeLight", "", float(rng.uniform(0.02, 0.08)), dome_color, True, None, 0.0)]
        fog = FOG_LINES[:3] + (((0.04, 0.05), (0.96, 0.05)), ((0.04, 0.22), (0.96, 0.22)))
    else:
        raise KeyError(family)
    return Case(family, seed, mpu, scale, sigma, albedo, ambient, box, tuple(lamps), fog, start)


FAMILIES = ("coloured-lamps", "outside-fog", "eight-lamps-three-fitted", "thin-fog", "centimetre-dense",
            "spot-rect-dome")

BOXES = [((-3.0, -1.0, -6.0), (0.9, 0.15, 0.1)), ((2.5, -1.0, -9.0), (0.15, 0.7, 0.2)),
         ((-1.0, -1.0, -13.0), (0.15, 0.25, 0.9)), ((3.5, -1.0, -18.0), (0.85, 0.8, 0.15))]


def _stage_text(case: Case, start: bool) -> str:
    s = case.scale
    lamps = ""
    for lamp in case.lamps:
        intensity, color = lamp.intensity, lamp.color
        if start and lamp.fitted:
            intensity = case.start_intensity if lamp.kind == "SphereLight" else (
                case.start_intensity / 20 if lamp.kind == "RectLight" else 0.05)
            color = (1.0, 1.0, 1.0)
        order = ('["xformOp:translate", "xformOp:rotateXYZ"]' if "rotateXYZ" in lamp.body and "translate" in lamp.body
                 else '["xformOp:translate"]' if "translate" in lamp.body else "[]")
        schemas = '(prepend apiSchemas = ["ShapingAPI"]) ' if "shaping" in lamp.body else ""
        lamps += (f'    def {lamp.kind} "{lamp.name}" {schemas}{{\n'
                  f"        float inputs:intensity = {intensity!r}\n        color3f inputs:color = {color}\n"
                  f"{lamp.body}        uniform token[] xformOpOrder = {order}\n    }}\n")
    fog = "" if start else (f"        float usdfog:extinction = {case.extinction!r}\n"
                            f"        float usdfog:albedo = {case.albedo!r}\n        float usdfog:ambient = {case.ambient!r}\n")
    boxes = "".join(f'    def Cube "Box{k}" {{\n        double size = {1.2 * s!r}\n'
                    f"        color3f[] primvars:displayColor = [{color}]\n"
                    f"        double3 xformOp:translate = {(s * p[0], s * (p[1] + 0.1), s * p[2])}\n"
                    '        uniform token[] xformOpOrder = ["xformOp:translate"]\n    }\n'
                    for k, (p, color) in enumerate(BOXES))
    lo, hi = case.fog_box
    g = -1.6 * s
    return HEADER.format(mpu=case.mpu) + f"""def Xform "World" {{
    def Camera "Camera" {{
        float focalLength = 18
        float horizontalAperture = 36
        float verticalAperture = 22.5
        float2 clippingRange = ({0.05 * s!r}, {200 * s!r})
        double3 xformOp:translate = (0, {0.3 * s!r}, {2 * s!r})
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }}
    def Mesh "Ground" {{
        int[] faceVertexCounts = [4]
        int[] faceVertexIndices = [0, 1, 2, 3]
        point3f[] points = [({-30 * s}, {g}, {5 * s}), ({30 * s}, {g}, {5 * s}), ({30 * s}, {g}, {-40 * s}), ({-30 * s}, {g}, {-40 * s})]
        color3f[] primvars:displayColor = [(0.35, 0.33, 0.3)]
    }}
{boxes}{lamps}    def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {{
{fog}        float3[] extent = [{lo}, {hi}]
    }}
}}
"""


def build(folder: pathlib.Path, case: Case, formats=FORMATS, size=(WIDTH, HEIGHT)) -> dict:
    """Write the case into `folder`: the start stage with its patterns and fit settings, the truth
    stage, and one target per format. Returns {"stage", "truth", "targets": {format: path}}."""
    from usdfog import camera as cam
    from usdfog import images
    from usdfog.render import Renderer
    from usdfog.usd import write
    from usdfog.usd.read import read_scene

    import OpenImageIO as oiio

    folder.mkdir(parents=True, exist_ok=True)
    stage, truth = folder / "scene.usda", folder / "truth.usda"
    stage.write_text(_stage_text(case, start=True))
    truth.write_text(_stage_text(case, start=False))
    truth_scene = read_scene(truth)
    with Renderer(truth_scene, *size) as renderer:
        linear = renderer.render()
    targets = {}
    display = images.display_encode(linear)
    for fmt in formats:
        if fmt == "exr":
            path = images.write_image(folder / "target.exr", linear)
        elif fmt == "png":
            path = images.write_image(folder / "target.png", linear)
        elif fmt.startswith("jpeg"):
            path = folder / f"target_q{fmt[4:]}.jpg"
            buf = oiio.ImageBuf(oiio.ImageSpec(size[0], size[1], 3, oiio.FLOAT))
            buf.set_pixels(oiio.ROI(), np.ascontiguousarray(display))
            buf.specmod().attribute("Compression", f"jpeg:{int(fmt[4:])}")
            buf.specmod().attribute("oiio:ColorSpace", "srgb_rec709_scene")
            if not buf.write(str(path), "uint8"):
                raise RuntimeError(buf.geterror())
        else:
            raise ValueError(fmt)
        targets[fmt] = path
    fitted = [f"/World/{l.name}" for l in case.lamps if l.fitted]
    every = len(fitted) == len(case.lamps)
    write.configure(stage, target=targets[formats[0]], scene_resolution=size, lights=None if every else fitted)
    scene = read_scene(stage)
    w, h = size
    for lamp in case.lamps:
        if lamp.glow and lamp.position is not None:
            (x, y), = cam.project(scene.camera, w, h, np.array([lamp.position]))[0]
            r = lamp.glow * w / WIDTH
            points = [(float(x), float(y)), (float(min(x + r, w - 1)), float(y))]
            write.add_pattern(stage, "glow", points, points, rings=4, samples=12)
    for (a, b) in case.fog_lines:
        points = [(a[0] * w, a[1] * h), (b[0] * w, b[1] * h)]
        write.add_pattern(stage, "fog", points, points, samples=24)
    return {"stage": stage, "truth": truth, "targets": targets}


def truth_values(case: Case) -> dict[str, float]:
    """The truth as the fit's parameter names (usdfog.fit.params): fog values and each fitted light's
    emission mean and colour log-ratios."""
    from usdfog.fit.params import emission_names, medium_names, ratios
    from usdfog.scene import Medium
    fog = Medium("/World/Fog", case.extinction, case.albedo, case.ambient, np.eye(4), np.zeros(3), np.ones(3))
    out = dict(zip(medium_names(fog), (case.extinction, case.albedo, case.ambient)))
    for lamp in case.lamps:
        if lamp.fitted:
            out.update(zip(emission_names(f"/World/{lamp.name}"), ratios(lamp.intensity * np.asarray(lamp.color))))
    return out


def fitted_values(stage, layer) -> dict[str, float]:
    from usdfog.fit.params import emission_names, medium_names, ratios
    from usdfog.scene import HEIGHT_FALLOFF
    from usdfog.usd.read import read_scene
    scene = read_scene(stage, layers=[layer])
    m = scene.medium
    out = dict(zip(medium_names(m), (m.extinction, m.albedo, m.ambient)))
    if m.height:
        out[HEIGHT_FALLOFF.parameter(m.path)] = m.height_falloff
    for light in scene.lights:
        out.update(zip(emission_names(light.path), ratios(light.emission)))
    return out


def relative_error(name: str, got: float, want: float) -> float:
    """Relative error of a value; a colour log-ratio's absolute error (it is relative already)."""
    if "/" in name.rsplit(".", 1)[-1]:
        return abs(got - want)
    return abs(got / want - 1) if want else abs(got)


# What --compare's "old" and "new" fits change in FitOptions: against the white-noise model, or (--residual)
# today's pre-filtered residuals against the JPEG's own domain.
AGAINST = {"model": ({"jpeg_model": "filter"}, {}), "residual": ({}, {"jpeg_residual": "ycbcr"})}


def fit_case(paths: dict, fmt: str, folder: pathlib.Path, options: dict | None = None) -> dict:
    """Fit one format's target, with these FitOptions changed; returns the summary with the fitted
    values and seconds."""
    from usdfog.job import job_from_fields, run_fit
    options = options or {}
    out = folder / f"fit_{fmt}{''.join('_' + str(v) for v in options.values())}.usda"
    job = job_from_fields(dict(stage=paths["stage"], target=paths["targets"][fmt], out=out))
    job = dataclasses.replace(job, options=dataclasses.replace(job.options, **options))
    started = time.perf_counter()
    summary = run_fit(job).to_json()
    summary["wall"] = time.perf_counter() - started
    summary["values"] = fitted_values(paths["stage"], out)
    return summary


def score(case: Case, summary: dict, reference: dict | None = None) -> dict:
    """Errors and z-scores of a fit's determined parameters against the truth (conditional ones
    against `reference`, the clean target's fit with the same parameters held, where given)."""
    from usdfog.scene import HEIGHT_FALLOFF
    truth = truth_values(case)
    values = summary["values"]
    conditional = summary.get("conditional", {})
    rows = {}
    for name, u in summary["uncertainty"].items():
        if name.endswith(HEIGHT_FALLOFF.name) and name not in truth:
            # The fit chose height fog where the truth is uniform (H infinite): its rate 1/H against 0,
            # sigma(1/H) = sigma_H / H^2, so z = H / sigma_H; no relative error exists for it.
            rows[name] = dict(error=math.nan, z=values[name] / u["sigma"] if u["sigma"] > 0 else math.inf,
                              conditional=False)
            continue
        want = truth[name]
        if name in conditional and reference is not None:
            want = reference["values"][name]
        err = values[name] - want
        rows[name] = dict(error=relative_error(name, values[name], want), z=err / u["sigma"] if u["sigma"] > 0 else math.inf,
                          conditional=name in conditional)
    held = sorted(summary["undetermined"])
    bare = {n: r for n, r in rows.items() if not r["conditional"]}
    return dict(status=summary["status"], held=held, rows=bare, conditional_rows={n: r for n, r in rows.items() if r["conditional"]},
                misfit=summary["objective"].get("misfit", {}).get("chiSquarePerDof", math.nan),
                max_error=max((r["error"] for r in bare.values() if r["error"] == r["error"]), default=math.nan),
                max_z=max((abs(r["z"]) for r in bare.values()), default=math.nan),
                seconds=summary["seconds"], wall=summary["wall"])


def built(cases: pathlib.Path | None, case: Case, formats: tuple[str, ...], tmp: pathlib.Path) -> tuple[dict, float]:
    """The case's stage, truth and targets (`build`) and the seconds building took: in `tmp`, or with
    `cases` in cases/FAMILY-SEED, built there once (its truth render is what a spot-rect-dome case
    costs most, 7 CPU minutes) and read back by later runs. The marker is written last, so a build
    that was cut short is built again."""
    folder = tmp if cases is None else cases / f"{case.family}-{case.seed}"
    marker = folder / "built.json"
    if cases is not None and marker.exists():
        kept = json.loads(marker.read_text())
        if set(formats) <= set(kept["targets"]):
            paths = {k: pathlib.Path(v) for k, v in kept["paths"].items()}
            return dict(paths, targets={f: pathlib.Path(t) for f, t in kept["targets"].items()}), kept["seconds"]
    started = time.perf_counter()
    paths = build(folder, case, formats)
    seconds = time.perf_counter() - started
    if cases is not None:
        marker.write_text(json.dumps(dict(paths={k: str(paths[k]) for k in ("stage", "truth")},
                                          targets={f: str(t) for f, t in paths["targets"].items()}, seconds=seconds)))
    return paths, seconds


def run_seed(family: str, seed: int, formats: tuple[str, ...], compare: tuple[str, ...], against: str = "model",
             cases: pathlib.Path | None = None) -> list[dict]:
    case = draw(family, seed)
    records = []
    old, new = AGAINST[against]
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        every = tuple(dict.fromkeys(("exr",) + formats + compare))
        paths, build_seconds = built(cases, case, every, folder)
        exr = fit_case(paths, "exr", folder)
        for fmt in every:
            runs = [({}, "new")] if fmt not in compare else [(old, "old"), (new, "new")]
            if fmt in compare and seed % 2:
                runs.reverse()         # alternate the order, so both see the same machine load
            for options, label in runs:
                summary = exr if fmt == "exr" and not options else fit_case(paths, fmt, folder, options)
                record = dict(family=family, seed=seed, format=fmt, model=label, **score(case, summary, exr))
                record["conditional"] = summary.get("conditional", {})
                # Where the time went: the truth render (once per case) and height fog's profile, one
                # decomposition per H tried, run where the uniform fit is not `converged` (fit/height.py).
                fog = summary["model"].get("fog") or {}
                record.update(build=build_seconds, steps=summary["model"]["steps"], fog=fog.get("model"),
                              falloffs=len(fog.get("profile", [])))
                records.append(record)
    return records


def _run(args):
    return run_seed(*args)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--families", default=",".join(FAMILIES))
    parser.add_argument("--formats", default=",".join(FORMATS))
    parser.add_argument("--compare", default="jpeg85", help="formats fitted with the old and the new model ('' for none)")
    parser.add_argument("--residual", action="store_true",
                        help="--compare today's residuals (old) with the JPEG domain's (new) instead of the models")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--json", type=pathlib.Path, help="also write every record here (rewritten after each case)")
    parser.add_argument("--cases", type=pathlib.Path,
                        help="build each case here once (FAMILY-SEED) and reuse it: one seed's formats in parallel runs")
    parser.add_argument("--out", type=pathlib.Path)
    parser.add_argument("--from-json", type=pathlib.Path, nargs="+", help="report these runs' records (merged) instead")
    parser.add_argument("--before", type=pathlib.Path, nargs="+", help="with --from-json: these runs' records beside them")
    args = parser.parse_args(argv)
    if args.from_json:
        load = lambda paths: [r for path in paths for r in json.loads(path.read_text())]
        records = load(args.from_json)
        text = (side_by_side(load(args.before), records) if args.before else
                report(records, math.nan, (math.nan,), (math.nan,), args, argv))
        if args.out:
            args.out.write_text(text)
        print(text)
        return 0
    compare = tuple(args.compare.split(",")) if args.compare else ()
    work = [(f, s, tuple(args.formats.split(",")), compare, "residual" if args.residual else "model", args.cases)
            for f in args.families.split(",") for s in range(args.first_seed, args.first_seed + args.seeds)]
    started = time.perf_counter()
    load = os.getloadavg()
    records = []
    with concurrent.futures.ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        for batch in pool.map(_run, work):
            records += batch
            r = batch[-1]
            print(f"{r['family']} {r['seed']}: " + ", ".join(f"{b['format']}/{b['model']} {b['status']} "
                                                           f"{100 * b['max_error']:.2f}% z {b['max_z']:.1f} {b['seconds']:.1f} s"
                                                           for b in batch), file=sys.stderr, flush=True)
            if args.json:      # after every case: a run stopped halfway keeps what it measured
                partial = args.json.with_name(args.json.name + ".part")
                partial.write_text(json.dumps(records, indent=1) + "\n")
                partial.replace(args.json)
    elapsed = time.perf_counter() - started
    text = report(records, elapsed, load, os.getloadavg(), args, argv)
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


def _median(values):
    values = [v for v in values if v == v]
    return float(np.median(values)) if values else math.nan


def _summary(rows) -> dict:
    """A group's RMS z, its converged cases beyond 3 sigma, median largest error and fit seconds."""
    zs = [row["z"] for r in rows for row in r["rows"].values()]
    return dict(fits=len(rows), rms=float(np.sqrt(np.mean(np.square(zs)))) if zs else math.nan,
                bad=sum(r["status"] == "converged" and r["max_z"] > 3 for r in rows),
                error=_median([r["max_error"] for r in rows]), wall=_median([r["wall"] for r in rows]))


def side_by_side(before, after) -> str:
    """Per family and format, and per format over the families: two runs' summaries (_summary), over
    the cases (family, seed) that both ran."""
    both = {(r["family"], r["seed"]) for r in before} & {(r["family"], r["seed"]) for r in after}
    before, after = ([r for r in records if (r["family"], r["seed"]) in both] for records in (before, after))
    lines = ["| family | format | fits | RMS z, before | after | converged > 3 sigma, before | after | "
             "median max error, before | after | median s, before | after |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    keys = list(dict.fromkeys((r["family"], r["format"]) for r in after))
    formats = list(dict.fromkeys(f for _, f in keys))
    groups = keys + [("all", f) for f in formats]
    for family, fmt in groups:
        pick = lambda records: [r for r in records if r["format"] == fmt and family in ("all", r["family"])
                                and r["model"] == "new"]
        b, a = _summary(pick(before)), _summary(pick(after))
        lines.append(f"| {family} | {fmt} | {a['fits']} | {b['rms']:.2f} | {a['rms']:.2f} | {b['bad']} | {a['bad']} | "
                     f"{100 * b['error']:.2f}% | {100 * a['error']:.2f}% | {b['wall']:.1f} | {a['wall']:.1f} |")
    return "\n".join(lines) + "\n"


def _time_table(records) -> list[str]:
    """Where the time went, per family: the truth render (once per case) and the fits that ran
    height fog's profile (one decomposition per H tried)."""
    shown = lambda values: f"{_median(values):.0f}" if values else "-"
    out = ["", "Where the time went, per family: the truth render (once per case, `build`) and the fits that ran "
           "height fog's profile (fit/height.py: one decomposition per H tried):", "",
           "| family | median truth render s | fits | with a profile | median H tried | median s with a profile | "
           "without |", "|---|---:|---:|---:|---:|---:|---:|"]
    for family in dict.fromkeys(r["family"] for r in records):
        rows = [r for r in records if r["family"] == family]
        profiled, plain = [r for r in rows if r["falloffs"]], [r for r in rows if not r["falloffs"]]
        builds = list({r["seed"]: r["build"] for r in rows}.values())
        out.append(f"| {family} | {shown(builds)} | {len(rows)} | {len(profiled)} | "
                   f"{shown([r['falloffs'] for r in profiled])} | {shown([r['wall'] for r in profiled])} | "
                   f"{shown([r['wall'] for r in plain])} |")
    return out


def report(records, elapsed, load0, load1, args, argv) -> str:
    """The markdown: per family and format, the statuses, the cases "converged" with an error above 3
    sigma, the RMS of error/sigma, the median largest error, chi-square per degree of freedom and the
    fit time; the conditional parameters; the compared format side by side."""
    command = "python benchmarks/references.py " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [f"`{command}`", "",
             f"{len(records)} fits, {elapsed / 60:.1f} min on {platform.node()} ({os.cpu_count()} cores; load "
             f"{load0[0]:.1f} at the start, {load1[0]:.1f} at the end), {args.jobs} processes.", "",
             "z = (fitted - truth) / reported sigma over every determined parameter that is not conditional "
             "(a conditional one is determined only given a held value, which its sigma is for: counted in the "
             "last column, with the median of their errors against the truth).", "",
             "| family | format | model | fits | converged | max abs z > 3 | converged, max abs z > 3 | other statuses | "
             "RMS z | max abs z | median max error | median chi2/dof | median s | conditional |",
             "|---|---|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---|"]
    groups = {}
    for r in records:
        groups.setdefault((r["family"], r["format"], r["model"]), []).append(r)
    for (family, fmt, model), rows in groups.items():
        zs = [row["z"] for r in rows for row in r["rows"].values()]
        converged = [r for r in rows if r["status"] == "converged"]
        bad = [r for r in converged if r["max_z"] > 3]
        others = {}
        for r in rows:
            if r["status"] != "converged":
                others[r["status"]] = others.get(r["status"], 0) + 1
        conditional = {}
        for r in rows:
            for name, c in r["conditional"].items():
                key = f"{name.rsplit('.', 1)[-1]} given {', '.join(n.rsplit('.', 1)[-1] for n in c['given'])}"
                conditional[key] = conditional.get(key, 0) + 1
        rms = float(np.sqrt(np.mean(np.square(zs)))) if zs else math.nan
        cond = [c["error"] for r in rows for c in r.get("conditional_rows", {}).values()]
        cond_error = f"; their median error {100 * _median(cond):.1f}%" if cond else ""
        lines.append(
            f"| {family} | {fmt} | {model} | {len(rows)} | {len(converged)} | "
            f"{sum(r['max_z'] > 3 for r in rows)} | {len(bad)} | "
            f"{', '.join(f'{k} {v}' for k, v in sorted(others.items())) or '-'} | {rms:.2f} | "
            f"{max((abs(z) for z in zs), default=math.nan):.1f} | {100 * _median([r['max_error'] for r in rows]):.2f}% | "
            f"{_median([r['misfit'] for r in rows]):.2f} | {_median([r['wall'] for r in rows]):.1f} | "
            f"{', '.join(f'{k} ({v})' for k, v in conditional.items()) or '-'}{cond_error} |")
    compare = tuple(args.compare.split(",")) if args.compare else ()
    if compare:
        what = ("today's residuals (`filtered`: the samples through the JPEG pre-filter, in RGB) and the JPEG's "
                "own domain (`ycbcr`: luma per sample, chroma per chroma block, each over its block-model sigma), "
                "both with the block model," if getattr(args, "residual", False) else
                "the error model before issue 19 (`filter`: white noise after the pre-filter, threshold "
                "10/255^2) and with the new one (`blocks`),")
        lines += ["", f"{', '.join(compare)}, the same targets fitted with {what} in turn in one process; errors "
                  "against the truth over every parameter the fit determined, conditional ones included; RMS z "
                  "and the converged cases beyond 3 sigma over the determined values that are not conditional:", "",
                  "| family | format | fits | median max error, old | new | median error over parameters, old | new | "
                  "RMS z, old | new | converged > 3 sigma, old | new | median s, old | new | time new / old |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        every = lambda r: [x["error"] for x in {**r["rows"], **r.get("conditional_rows", {})}.values()]
        families = list(dict.fromkeys(r["family"] for r in records))
        for fmt in compare:
            for family in families + ["all"]:
                pick = lambda model: [r for key, rows in groups.items() for r in rows
                                      if key[1:] == (fmt, model) and family in ("all", key[0])]
                old, new = pick("old"), pick("new")
                if not old or not new:
                    continue
                o, n = _summary(old), _summary(new)
                lines.append(
                    f"| {family} | {fmt} | {len(new)} | {100 * _median([max(every(r), default=math.nan) for r in old]):.2f}% | "
                    f"{100 * _median([max(every(r), default=math.nan) for r in new]):.2f}% | "
                    f"{100 * _median([e for r in old for e in every(r)]):.3f}% | "
                    f"{100 * _median([e for r in new for e in every(r)]):.3f}% | "
                    f"{o['rms']:.2f} | {n['rms']:.2f} | {o['bad']} | {n['bad']} | "
                    f"{o['wall']:.1f} | {n['wall']:.1f} | {n['wall'] / o['wall']:.2f} |")
    lines += ["", "Per family over its JPEG and PNG fits (issue 19's acceptance: RMS z between 0.7 and 1.5), "
              "every determined value that is not conditional:", "",
              "| family | model | fits | values | RMS z |", "|---|---|---:|---:|---:|"]
    models = [m for m in ("new", "old") if any(r["model"] == m for r in records)]
    for family in dict.fromkeys(r["family"] for r in records):
        for model in models:
            rows = [r for r in records if r["family"] == family and r["format"] != "exr" and r["model"] == model]
            zs = [row["z"] for r in rows for row in r["rows"].values()]
            lines.append(f"| {family} | {model} | {len(rows)} | {len(zs)} | "
                         f"{float(np.sqrt(np.mean(np.square(zs)))) if zs else math.nan:.2f} |")
    if all("build" in r for r in records):
        lines += _time_table(records)
    lines += ["", "Cases converged with max abs z > 3:", ""]
    worst = [r for r in records if r["status"] == "converged" and r["max_z"] > 3]
    lines += [f"- {r['family']} seed {r['seed']} {r['format']} ({r['model']}): max abs z {r['max_z']:.1f}, error "
              f"{100 * r['max_error']:.2f}%" for r in worst] or ["- none"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
