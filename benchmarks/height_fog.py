"""Height fog (issue 24): fits over a decade of H from the schema fallbacks, a uniform target, and the
forward render against Mitsuba's heterogeneous medium at single scattering.

    python benchmarks/height_fog.py [--falloffs 1.5,4.5,15] [--spp 4096] [--size 48x32] [--forward-only] [--out FILE.md]

1. The street example (tests/test_height_fog.py's truth: sigma_t0 0.12, albedo 0.75, L_m 0.05, two
   lamps recoloured; h0 0) rendered at 120x80 with H in --falloffs (the lamps hang at 4.5), fitted
   with `usdfog fit`'s defaults from the fallbacks (extinction 0, albedo and ambient unauthored, no
   falloff): the model chosen, sigma_t0 and H and their errors, the worst light channel, the fit's
   evaluations and seconds.
2. The same stage and patterns against the uniform target (H 0): the model chosen and the seconds.
3. The forward test's scene (a ground, a point light, H 1.5): Mitsuba's image (two seeds of --spp)
   against usdfog 4x supersampled, the channel means' relative difference and the largest per-pixel
   difference in 8-bit display steps (both rendered at single scattering).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _fit(tmp: pathlib.Path, falloff: float, capture) -> dict:
    import contextlib
    from fitting import fit, setup
    from test_fit import _from_fallbacks, _lamp_patterns
    from test_height_fog import height_truth
    with contextlib.redirect_stdout(capture.out), contextlib.redirect_stderr(capture.err):
        stage = setup(tmp, "street_lamps", height_truth(falloff), capture)
        _from_fallbacks(stage)
        _lamp_patterns(capture, stage)
        started = time.perf_counter()
        result = fit(capture, stage)
    result["wall"] = time.perf_counter() - started
    return stage, result


def fits(falloffs) -> list[str]:
    import numpy as np
    from fitting import Capture, emissions
    from usdfog.usd.read import read_scene
    lines = ["| H (truth) | model | sigma_t0 | error | H fitted | error | H 1-sigma | worst light channel | "
             "evaluations | fit s |", "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for falloff in [*falloffs, 0.0]:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = pathlib.Path(tmp)
            stage, result = _fit(tmp, falloff, Capture())
            out = tmp / "street_lamps.fogfit.usda"
            fitted = read_scene(stage, layers=[out]).medium
            truth = read_scene(stage, layers=[tmp / "truth.usda"]).medium
            truth_e = emissions(stage, [tmp / "truth.usda"])
            worst = max(float(np.max(np.abs(e / truth_e[p] - 1))) for p, e in emissions(stage, [out]).items())
            sigma = result["uncertainty"].get("/World/Fog.usdfog:height:falloff", {}).get("sigma")
            h_error = (f"{100 * (fitted.height_falloff / falloff - 1):+.3f}%" if falloff else
                       "-" if fitted.height_falloff == 0 else f"{fitted.height_falloff:g} (uniform truth)")
            lines.append(
                f"| {falloff:g} | {result['model']['fog']['model']} | {fitted.extinction:.5g} | "
                f"{100 * (fitted.extinction / truth.extinction - 1):+.3f}% | {fitted.height_falloff:.5g} | {h_error} | "
                f"{'-' if sigma is None else f'{sigma:.3g}'} | {100 * worst:.3f}% | {result['evaluations']} | "
                f"{result['seconds']:.1f} |")
            print(lines[-1], flush=True)
    return lines


def forward(spp: int, size=(48, 32)) -> list[str]:
    import numpy as np
    from usdfog import pathtrace
    from usdfog.images import display_encode
    from usdfog.usd.read import read_scene
    import conftest
    from test_pathtrace import CAMERA, GROUND, LAMP, _usdfog
    from test_height_fog import height_fog_usda
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "scene.usda"
        path.write_text(conftest.HEADER + 'def Xform "World" {\n' + conftest.camera_usda(**CAMERA) + GROUND + LAMP
                        + height_fog_usda(0.25, 0.8, 1.5, 1.0, 0.0, (-10, -1, -10), (10, 10, 10)) + "\n}\n")
        scene = read_scene(path)
        w, h = size
        started = time.perf_counter()
        ref, _ = _usdfog(scene, w, h, 4, 400)
        a, b = (pathtrace.render(scene, w, h, spp=spp, max_depth=pathtrace.SINGLE_SCATTER_DEPTH, seed=s)
                for s in (1, 2))
        m = (a + b) / 2
        seconds = time.perf_counter() - started
    means = m.mean(axis=(0, 1)) / ref.mean(axis=(0, 1)) - 1
    display = np.abs(display_encode(m) - display_encode(ref)) * 255
    noise = np.abs(display_encode(a) - display_encode(b)) * 255 / 2      # the two seeds' half difference
    return [f"- {w}x{h}, Mitsuba {2 * spp} spp in all against usdfog 4x supersampled at 400 steps ({seconds:.0f} s):",
            f"  channel means {', '.join(f'{100 * x:+.3f}%' for x in means)}; display difference: largest "
            f"{display.max():.2f}/255, 99th percentile {np.percentile(display, 99):.2f}/255, mean {display.mean():.3f}/255; "
            f"Mitsuba's own noise (half its two seeds' difference): largest {noise.max():.2f}/255, mean {noise.mean():.3f}/255"]


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--falloffs", default="1.5,4.5,15")
    parser.add_argument("--spp", type=int, default=4096)
    parser.add_argument("--size", default="48x32", help="the forward test's resolution")
    parser.add_argument("--forward-only", action="store_true")
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args(argv)
    falloffs = [float(x) for x in args.falloffs.split(",")]
    lines = ["## Height fog (benchmarks/height_fog.py)", ""]
    if not args.forward_only:
        lines += ["### Fits from the fallbacks", ""] + fits(falloffs)
    lines += ["", "### Forward: usdfog against Mitsuba's heterogeneous medium, single scattering", ""]
    lines += forward(args.spp, tuple(int(v) for v in args.size.split("x")))
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
