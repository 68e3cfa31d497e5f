"""Where the multiple-scattering model departs from the path tracer at a case's truth, region by region.

    python benchmarks/multiple_parts.py [--scene god_rays] [--width 150] [--spp 64] [--cache DIR]
                                        [--variants full,black] [--cells 6000] [--subsamples 2]

At the truth of `benchmarks/multiple.py`'s case (the example's look, L_m 0; the courtyard's stage),
Mitsuba 3 (usdfog.pathtrace, `volpath`) renders max_depth 2 (direct light and single scattering:
exactly usdfog's single-scattering model, pathtrace.py) and max_depth 64, two seeds each, and usdfog
renders the same scene with `usdfog:scattering` single and multiple (2x supersampled, tolerance 0.03).
Per block of --block pixels it prints

- single: usdfog single / Mitsuba depth 2 (should be 1: the units and the direct light),
- indirect: (usdfog multiple - single) / (Mitsuba 64 - Mitsuba 2), the multiple-scattering part alone,
  with the two seeds' standard error of that ratio in brackets,

and the image means. Variants: `full` (the scene's materials), `black` (every surface kd 0, ks 0:
the fog's own scattering alone) and `black:PART` (the meshes whose prim path holds PART black). --cells and --subsamples change usdfog's grid (RenderOptions.
indirect_cells, indirect/model.SUBSAMPLES) for the usdfog side only. Mitsuba's renders are cached in
--cache/parts (one .npy per scene, variant, depth, seed, size and spp).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
SEEDS = (101, 102)


def truth_scene(name: str, folder: pathlib.Path):
    """The case's scene at its truth (benchmarks/multiple.py's build_case), multiple scattering."""
    import multiple
    multiple._load()
    from usdfog.usd.read import read_scene
    stage, _, truth = multiple.build_case(name, folder / name, 300)
    scene = read_scene(stage, layers=[truth])
    # L_m 0 (the truth layers set it only where the example's look does; god_rays' stage has 0.05).
    medium = dataclasses.replace(scene.medium.with_scattering("multiple"), ambient=0.0)
    return dataclasses.replace(scene, medium=medium)


def variant(scene, kind: str):
    """`full`: the scene; `black`: every surface black; `black:PART`: the meshes whose prim path holds PART."""
    from usdfog.scene import Material
    if kind == "full":
        return scene
    part = kind.partition(":")[2]
    black = Material("", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0, "default")
    return dataclasses.replace(scene, meshes=tuple(dataclasses.replace(m, material=black) if part in m.path else m
                                                   for m in scene.meshes))


def mitsuba(scene, key: str, W: int, H: int, spp: int, depth: int, folder: pathlib.Path) -> np.ndarray:
    """(seeds, H, W, 3) Mitsuba renders, cached."""
    from usdfog import pathtrace
    out = []
    for seed in SEEDS:
        path = folder / f"{key}_d{depth}_s{seed}_{W}x{H}_{spp}.npy"
        if not path.exists():
            started = time.perf_counter()
            np.save(path, pathtrace.render(scene, W, H, spp=spp, max_depth=depth, seed=seed))
            print(f"  mitsuba {path.name}: {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
        out.append(np.load(path))
    return np.stack(out)


def usdfog(scene, W: int, H: int, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """usdfog's (single, multiple) renders, 2x supersampled and box-averaged to W x H."""
    from usdfog.render import Renderer, RenderOptions
    options = RenderOptions(tolerance=0.03, indirect_cells=cells)
    with Renderer(scene, 2 * W, 2 * H, options) as renderer:
        multiple = renderer.render()
        single = renderer.render(medium=scene.medium.with_scattering("single"))
    down = lambda a: a.reshape(H, 2, W, 2, 3).mean(axis=(1, 3))
    return down(single), down(multiple)


def luma(a: np.ndarray) -> np.ndarray:
    return a @ np.array([0.2126, 0.7152, 0.0722])


def blocks(a: np.ndarray, b: int) -> np.ndarray:
    H, W = a.shape[-2:]
    return a[..., :H - H % b, :W - W % b].reshape(*a.shape[:-2], H // b, b, W // b, b).mean(axis=(-3, -1))


def table(title: str, ratio: np.ndarray, error: np.ndarray | None = None) -> list[str]:
    cols = ratio.shape[1]
    rows = [f"{title}", "", "| row \\ column | " + " | ".join(str(c) for c in range(cols)) + " |",
            "|---|" + "---:|" * cols]
    for r in range(ratio.shape[0]):
        cells = [f"{ratio[r, c]:.2f}" + (f" ({error[r, c]:.2f})" if error is not None else "") for c in range(cols)]
        rows.append(f"| {r} | " + " | ".join(cells) + " |")
    return rows + [""]


def compare(scene, key: str, W: int, H: int, spp: int, cells: int, block: int, folder: pathlib.Path) -> list[str]:
    started = time.perf_counter()
    single, multiple = (luma(a) for a in usdfog(scene, W, H, cells))
    seconds = time.perf_counter() - started
    d2, d64 = (luma(mitsuba(scene, key, W, H, spp, d, folder)) for d in (2, 64))
    ours = multiple - single
    theirs = d64 - d2                                            # (seeds, H, W), independent seeds
    s_ratio = blocks(single, block) / blocks(d2.mean(0), block)
    b_ours, b_theirs = blocks(ours, block), blocks(theirs, block)
    i_ratio = b_ours / b_theirs.mean(0)
    # The ratio's standard error from the two seeds' spread (the mean of two: |a - b| / 2).
    i_error = np.abs(i_ratio) * np.abs(b_theirs[0] - b_theirs[1]) / 2 / np.abs(b_theirs.mean(0))
    means = (f"image means (luma): usdfog single {single.mean():.5f}, multiple {multiple.mean():.5f}; "
             f"Mitsuba depth 2 {d2.mean():.5f} (seeds {d2.mean(axis=(1, 2))[0]:.5f}, {d2.mean(axis=(1, 2))[1]:.5f}), "
             f"depth 64 {d64.mean():.5f} ({d64.mean(axis=(1, 2))[0]:.5f}, {d64.mean(axis=(1, 2))[1]:.5f}); "
             f"single {single.mean() / d2.mean():.3f}, indirect {ours.mean() / theirs.mean():.3f}, "
             f"whole {multiple.mean() / d64.mean():.3f}; usdfog {seconds:.1f} s")
    share = blocks(theirs.mean(0), block) / blocks(d64.mean(0), block)
    return [f"### {key}, {W}x{H}, {spp} spp x {len(SEEDS)} seeds, cells {cells}", "", means, "",
            *table(f"single: usdfog / Mitsuba depth 2, {block}-px blocks", s_ratio),
            *table("indirect: usdfog (multiple - single) / Mitsuba (64 - 2) (standard error)", i_ratio, i_error),
            *table("Mitsuba's indirect share of its depth-64 image", share)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", default="god_rays")
    parser.add_argument("--width", type=int, default=150)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--block", type=int, default=25)
    parser.add_argument("--cells", type=int, default=6000)
    parser.add_argument("--subsamples", type=int, default=None)
    parser.add_argument("--variants", default="full,black")
    parser.add_argument("--cache", type=pathlib.Path, default=pathlib.Path(tempfile.gettempdir()) / "usdfog-multiple")
    args = parser.parse_args(argv)
    folder = args.cache / "parts"
    folder.mkdir(parents=True, exist_ok=True)
    scene = truth_scene(args.scene, args.cache / "targets")
    if args.subsamples:
        from usdfog.indirect import model
        model.SUBSAMPLES = args.subsamples
    from usdfog import camera as cam
    W, H = cam.default_resolution(scene.camera, args.width)
    lines = []
    for kind in args.variants.split(","):
        lines += compare(variant(scene, kind), f"{args.scene}_{kind.replace(':', '-').replace('/', '_')}", W, H, args.spp, args.cells, args.block, folder)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
