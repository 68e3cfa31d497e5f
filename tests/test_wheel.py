"""The wheel is complete on its own: built from the repository, installed into a fresh virtual
environment outside it, `usdfog render` works with shaders and schemas taken from the wheel."""

from __future__ import annotations

import os
import shutil
import site
import struct
import subprocess
import sys
import tomllib
import venv
import zipfile
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement

from test_cli_errors import stage_text

ROOT = Path(__file__).resolve().parents[1]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
WHEEL_FILES = ("usdfog/shaders/march.glsl", "usdfog/schemas/plugInfo.json",
               "usdfog/schemas/generatedSchema.usda")


def _env() -> dict[str, str]:
    """The environment for child processes: nothing that would put the repository on sys.path."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    env["PYTHONNOUSERSITE"] = "1"
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


def _run(args, *, cwd: Path, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], cwd=cwd, env=_env(), capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def _check(result: subprocess.CompletedProcess, what: str):
    assert result.returncode == 0, (f"{what} exited {result.returncode}\n"
                                    f"--- stdout\n{result.stdout[-4000:]}\n--- stderr\n{result.stderr[-4000:]}")


def _copy_source(dst: Path):
    """What a fresh checkout has (tracked files and untracked ones git does not ignore), so stale
    build/ or *.egg-info folders of the working tree cannot leak into the wheel."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                                cwd=ROOT, capture_output=True, check=True, timeout=60).stdout
        names = [n for n in listed.decode().split("\0") if n]
    except (OSError, subprocess.SubprocessError):
        names = []
    if not names:  # not a git checkout (an unpacked archive): everything but the usual outputs
        shutil.copytree(ROOT, dst, symlinks=True, dirs_exist_ok=True, ignore=shutil.ignore_patterns(
            ".git", ".venv", "build", "dist", "out", "*.egg-info", "__pycache__", ".pytest_cache"))
        return
    for name in names:
        src = ROOT / name
        if not src.is_file():  # deleted but not yet staged, or a submodule
            continue
        target = dst / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, target)


def _build_requirements_met() -> bool:
    """Whether the running environment has [build-system] requires, so the build needs no isolation."""
    with open(ROOT / "pyproject.toml", "rb") as f:
        requires = tomllib.load(f).get("build-system", {}).get("requires", [])
    for text in requires:
        requirement = Requirement(text)
        try:
            installed = metadata.version(requirement.name)
        except metadata.PackageNotFoundError:
            return False
        if not requirement.specifier.contains(installed, prereleases=True):
            return False
    return True


def _build_wheel(src: Path, outdir: Path) -> Path:
    args = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", outdir]
    if _build_requirements_met():
        args.append("--no-build-isolation")
    _check(_run([*args, src], cwd=src, timeout=300), "pip wheel")
    wheels = sorted(outdir.glob("usdfog-*.whl"))
    assert len(wheels) == 1, f"expected one usdfog wheel in {outdir}, found {wheels}"
    return wheels[0]


def _dependency_dirs() -> list[Path]:
    """The running interpreter's site-packages folders: where usdfog's dependencies are installed."""
    dirs: list[Path] = []
    for entry in [*site.getsitepackages(), *sys.path]:
        if not entry:
            continue
        path = Path(entry).resolve()
        if path.name in ("site-packages", "dist-packages") and path.is_dir() and path not in dirs:
            dirs.append(path)
    assert dirs, f"no site-packages folder on sys.path: {sys.path}"
    assert ROOT not in dirs
    return dirs


def _inside(path: Path, folder: Path) -> bool:
    return path.resolve().is_relative_to(folder.resolve())


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG (starts {data[:8]!r})"
    length, chunk = struct.unpack(">I4s", data[8:16])
    assert chunk == b"IHDR" and length == 13, f"{path}: first chunk is {chunk!r}, not IHDR"
    return struct.unpack(">II", data[16:24])


def test_every_subpackage_is_in_the_wheel():
    """pyproject lists its packages by hand (shaders/ and schemas/ are mapped in), so a new
    subpackage must be named there; this says so in a second rather than after a wheel build."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(init.parent.relative_to(ROOT).parts)
             for init in (ROOT / "usdfog").rglob("__init__.py")}
    assert found <= listed, f"pyproject.toml [tool.setuptools] packages lacks {sorted(found - listed)}"


def test_wheel_installs_and_renders_outside_the_repository(tmp_path):
    assert not _inside(tmp_path, ROOT), "pytest's tmp_path must lie outside the repository"
    src, wheels, env_dir, work = (tmp_path / n for n in ("src", "wheels", "env", "work"))
    for folder in (src, wheels, work):
        folder.mkdir()

    _copy_source(src)
    wheel = _build_wheel(src, wheels)
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = [n for n in WHEEL_FILES if n not in names]
    assert not missing, f"{wheel.name} lacks {missing}"

    # A bare venv (no system site-packages, no pip); the running pip installs the wheel into it.
    venv.EnvBuilder(system_site_packages=False, with_pip=False, symlinks=os.name != "nt").create(env_dir)
    python = env_dir / "bin" / "python"
    _check(_run([sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps",
                 "--no-index", wheel], cwd=work), "pip install of the wheel")

    # The dependencies (usd-core, moderngl, ...) come from the running interpreter's site-packages,
    # appended after the new venv's own, where the wheel's usdfog lies.
    purelib = _run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=work)
    _check(purelib, "sysconfig")
    site_packages = Path(purelib.stdout.strip())
    assert _inside(site_packages, env_dir)
    (site_packages / "zz_usdfog_test_dependencies.pth").write_text(
        "".join(f"{d}\n" for d in _dependency_dirs()))

    where = _run([python, "-c", "import usdfog.gl, usdfog.usd; print(usdfog.gl.shader_dir()); "
                  "import importlib.resources as r; print(r.files('usdfog.schemas'))"], cwd=work)
    _check(where, "import usdfog")
    lines = where.stdout.strip().splitlines()
    assert len(lines) == 2, where.stdout
    for line in lines:
        path = Path(line)
        assert _inside(path, env_dir), f"{path} is not inside the new venv {env_dir}"
        assert not _inside(path, ROOT), f"{path} is inside the repository"
    assert (Path(lines[0]) / "march.glsl").is_file()
    assert (Path(lines[1]) / "plugInfo.json").is_file()

    stage = work / "small.usda"
    stage.write_text(stage_text())      # test_cli_errors' valid stage: a camera, a lamp, a ground, fog
    render = _run([env_dir / "bin" / "usdfog", "render", stage.name, "-o", "out.png",
                   "--resolution", "64x48", "--steps", "16"], cwd=work)
    _check(render, "usdfog render")
    # The schema plugin from the wheel registered FogMediumAPI, so the fog was found.
    assert "no Volume with FogMediumAPI" not in render.stderr, render.stderr
    out = work / "out.png"
    assert out.is_file(), f"usdfog render wrote no {out}"
    assert _png_size(out) == (64, 48)
