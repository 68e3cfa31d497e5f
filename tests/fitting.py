"""Synthetic fit set-ups: a copy of an example stage, a target rendered from hidden values, patterns."""

import atexit
import json
import os
import pathlib
import shutil
import tempfile

import numpy as np

from usdfog import camera as cam
from usdfog.cli import main
from usdfog.usd.read import read_scene

REPO = pathlib.Path(__file__).resolve().parents[1]
W, H = 120, 80          # the scene image and the target, small to keep the suite fast
STEPS = 48


class Capture:
    """What these helpers want of pytest's capsys, outside pytest (the benchmarks): the CLI's output,
    printed while sys.stdout and sys.stderr are redirected to `out` and `err`."""

    def __init__(self):
        import io
        self.out, self.err = io.StringIO(), io.StringIO()

    def readouterr(self):
        out, err = self.out.getvalue(), self.err.getvalue()
        self.out.seek(0), self.out.truncate(), self.err.seek(0), self.err.truncate()
        return out, err


def check_trials_against_march(scene, size: tuple[int, int], steps: int, values) -> None:
    """The decomposition's trials, exact and tabulated in sigma_t, against the renderer's march at
    every 4th pixel of an image of `size`, at each (sigma_t, albedo) of `values` (ambient 0.04)."""
    w, h = size
    from usdfog.fit.params import extinction_range
    from usdfog.fit.trials import Trials, sigma_grid
    from usdfog.render import Renderer
    ys, xs = np.mgrid[0:h:4, 0:w:4]
    pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
    scale, upper = extinction_range(scene.medium)
    with Renderer(scene, w, h) as renderer:
        exact = Trials(renderer.decompose(pixels, steps=steps))
        table = Trials(renderer.decompose(pixels, steps=steps, sigma=sigma_grid(upper, scale)), sigma_scale=scale)
        for sigma_t, albedo in values:
            medium = scene.medium.with_values(sigma_t, albedo, 0.04)
            march = renderer.render_pixels(pixels, None, medium, steps=steps)
            assert np.abs(exact.radiance(medium, scene.lights) / march - 1).max() < 1e-4
            assert np.abs(table.radiance(medium, scene.lights) / march - 1).max() < 2e-3


def run(capsys, *args) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


# What setup made, by its arguments (edits aside), in a folder of its own: a later call with the same
# arguments copies those files instead of rendering the target again (17 tests ask for the same one).
_PREPARED: dict[tuple, pathlib.Path] = {}


def _forget_prepared():
    for folder in _PREPARED.values():
        shutil.rmtree(folder, ignore_errors=True)


atexit.register(_forget_prepared)


def _usd_value(value) -> tuple[str, str]:
    """An attribute's name suffix and value as a layer writes them: a dict is time samples."""
    if isinstance(value, dict):
        return ".timeSamples", "{" + ", ".join(f"{t}: {v}" for t, v in value.items()) + "}"
    return "", f'"{value}"' if isinstance(value, str) else str(value)


def overs(lights: dict[str, tuple] = {}, sublayer: str | None = None, **fog) -> str:
    """A layer of opinions over an example's lights and fog (a target's truth, a shot's own): per
    light under /World/Lights its (intensity, colour) or (intensity,), and the fog's usdfog: attributes
    by name (height_falloff: usdfog:height:falloff; scattering is a token). A number, a tuple, a
    string or a dict of time samples. With `sublayer`, a whole layer over it; else the body that
    setup's `truth` and _td_shot's take (they write the header)."""
    text = ""
    if sublayer is not None:
        text = f"#usda 1.0\n(\n    subLayers = [@{sublayer}@]\n)\n\n"
    text += 'over "World" {\n'
    if lights:
        text += '    over "Lights" {\n'
        for name, (intensity, *color) in lights.items():
            suffix, value = _usd_value(intensity)
            text += f'        over "{name}" {{\n            float inputs:intensity{suffix} = {value}\n'
            text += "".join(f"            color3f inputs:color = {c}\n" for c in color) + "        }\n"
        text += "    }\n"
    if fog:
        text += '    over "Fog" {\n'
        for name, v in fog.items():
            suffix, value = _usd_value(v)
            kind = "uniform token" if name == "scattering" else "float"
            text += f"        {kind} usdfog:{name.replace('_', ':')}{suffix} = {value}\n"
        text += "    }\n"
    return text + "}\n"


def setup(tmp_path, example: str, truth: str, capsys, target_name="target.exr", size=(W, H), edit=None) -> pathlib.Path:
    """Copy examples/<example> (its text through `edit`, when given), write the truth layer, render
    the target from it, set the fit up. Without `edit`, the second set-up of the same arguments
    copies the first one's files (the stage, its sidecar, the truth, the target: the settings name
    the target relative to the stage)."""
    key = None if edit is not None else (example, truth, target_name, tuple(size))
    if key in _PREPARED:
        for name in os.listdir(_PREPARED[key]):
            if os.path.isfile(_PREPARED[key] / name):
                shutil.copyfile(_PREPARED[key] / name, tmp_path / name)
        return tmp_path / f"{example}.usda"
    folder = tmp_path if key is None else pathlib.Path(tempfile.mkdtemp(prefix="usdfog-setup-"))
    stage = _prepare(folder, example, truth, capsys, target_name, size, edit)
    if key is None:
        return stage
    _PREPARED[key] = folder
    return setup(tmp_path, example, truth, capsys, target_name, size)


def _prepare(folder, example, truth, capsys, target_name, size, edit) -> pathlib.Path:
    src = REPO / "examples" / example / f"{example}.usda"
    stage = folder / src.name
    shutil.copyfile(src, stage)
    if edit is not None:
        stage.write_text(edit(stage.read_text()))
    (folder / "truth.usda").write_text("#usda 1.0\n" + truth)
    code, _, err = run(capsys, "render", stage, "--layer", folder / "truth.usda", "-o", folder / target_name,
                       "--resolution", f"{size[0]}x{size[1]}", "--steps", STEPS)
    assert code == 0, err
    code, _, err = run(capsys, "pattern", "settings", stage, "--target-image", folder / target_name,
                       "--scene-resolution", f"{size[0]}x{size[1]}")
    assert code == 0, err
    return stage


def refuses_multiple_scattering(capsys, stage: pathlib.Path, fog: str):
    """`usdfog fit STAGE --scattering multiple` over fog that is not uniform (`fog`: what the error
    says it is) is refused in one line, exit 4, and writes no layer: multiple scattering is traced in
    uniform fog only."""
    code, out, err = run(capsys, "fit", stage, "--steps", 48, "--scattering", "multiple")
    assert code == 4 and out == "" and len(err.strip().splitlines()) == 1, err
    assert err.startswith("usdfog: error: /UsdFogFit.usdfog:fit:scattering: multiple scattering is not fitted in "
                          + fog), err
    assert not stage.with_suffix(".fogfit.usda").exists()


def light_pixels(stage, size=(W, H)) -> dict[str, np.ndarray]:
    scene = read_scene(stage)
    return {l.path: cam.project(scene.camera, *size, l.position[None])[0][0] for l in scene.lights if l.local}


def add(capsys, stage, kind, scene, target=None, *extra):
    def fmt(points):
        return ":".join(f"{x:.3f},{y:.3f}" for x, y in points)
    args = ["pattern", "add", stage, kind, "--scene", fmt(scene), "--target", fmt(target or scene), *extra]
    code, out, err = run(capsys, *args)
    assert code == 0, err
    return out.strip()


def fit(capsys, stage, *extra) -> dict:
    code, out, err = run(capsys, "fit", stage, "--steps", STEPS, "--json", *extra)
    assert code == 0, err
    return json.loads(out)


def emissions(stage, layers=()) -> dict[str, np.ndarray]:
    return {l.path: l.emission for l in read_scene(stage, layers=layers).lights}


def medium(stage, layers=()):
    m = read_scene(stage, layers=layers).medium
    return np.array([m.extinction, m.albedo, m.ambient])


def validation_errors(stage) -> list[str]:
    """UsdValidation's errors on a composed stage, less one that is the installation's: usd-core ships
    without UsdMtlx, so Sdr knows no MaterialX node (ND_*) of the fog material (MaterialX itself
    validates that network, tests/test_materialx.py)."""
    from pxr import UsdValidation
    ctx = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    errors = [e.GetMessage() for e in ctx.Validate(stage) if e.GetType() == UsdValidation.ValidationErrorType.Error]
    return [m for m in errors if not ("shaderId 'ND_" in m and "not found in sdrRegistry" in m)]
