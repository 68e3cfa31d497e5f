"""Image files: linear EXR through OpenEXR, display-referred PNG through OpenColorIO, atomically."""

from __future__ import annotations

import contextlib
import functools
import os
import pathlib
import tempfile

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import PyOpenColorIO as ocio

from .errors import OutputError

OCIO_CONFIG = "ocio://cg-config-latest"     # OCIO's built-in CG config
SCENE_LINEAR = "Linear Rec.709 (sRGB)"      # the rendering colour space: UsdLux colours are Rec.709 primaries
DISPLAY = "sRGB - Display"
DEFAULT_VIEW = "Un-tone-mapped"             # the plain sRGB encoding; "ACES 2.0 - SDR 100 nits (Rec.709)" tone-maps
OUTPUT_FORMATS = (".exr", ".png")


@functools.cache
def _config() -> ocio.Config:
    return ocio.Config.CreateFromFile(OCIO_CONFIG)


def views() -> list[str]:
    return list(_config().getViews(DISPLAY))


@functools.cache
def _display_processor(view: str):
    config = _config()
    if view not in config.getViews(DISPLAY):
        raise OutputError(f"--view {view!r}: not a view of {DISPLAY!r} ({', '.join(config.getViews(DISPLAY))})")
    transform = ocio.DisplayViewTransform(src=SCENE_LINEAR, display=DISPLAY, view=view)
    return config.getProcessor(transform).getDefaultCPUProcessor()


def display_encode(linear_rgb: np.ndarray, view: str = DEFAULT_VIEW) -> np.ndarray:
    """Scene-linear RGB -> display-referred RGB in [0, 1] for the sRGB display."""
    pixels = np.ascontiguousarray(linear_rgb, dtype=np.float32).copy()
    _display_processor(view).applyRGB(pixels)
    return np.clip(pixels, 0.0, 1.0)


def check_output(path: str | os.PathLike, formats=OUTPUT_FORMATS) -> pathlib.Path:
    """Fail before any work when `path` cannot be written as one of `formats`."""
    path = pathlib.Path(path)
    if path.suffix.lower() not in formats:
        raise OutputError(f"{path}: unknown output format {path.suffix or '(none)'} (use {', '.join(formats)})")
    if path.is_dir():
        raise OutputError(f"{path}: is a directory")
    parent = path.parent if str(path.parent) else pathlib.Path(".")
    if not parent.is_dir():
        raise OutputError(f"{path}: directory {parent} does not exist")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{path}: not writable")
    # os.access says yes to root everywhere; creating the sibling temp file is the real test.
    with atomic_path(path, replace=False):
        pass
    return path


@contextlib.contextmanager
def atomic_path(path: pathlib.Path, replace: bool = True):
    """A temporary sibling of `path` (same suffix) that replaces `path` only on success."""
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
        os.close(fd)
    except OSError as exc:
        raise OutputError(f"{path}: not writable ({exc.strerror})") from None
    try:
        yield tmp
        if replace:
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror})") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def write_image(path: str | os.PathLike, linear_rgb: np.ndarray, *, view: str = DEFAULT_VIEW,
                metadata: dict[str, str] | None = None) -> pathlib.Path:
    """Write (H, W, 3) scene-linear RGB as EXR (linear, 32-bit float) or PNG (display-referred, 8 bit)."""
    path = check_output(path)
    rgb = np.ascontiguousarray(linear_rgb, dtype=np.float32)
    with atomic_path(path) as tmp:
        if path.suffix.lower() == ".exr":
            header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
            header.update(metadata or {})
            with OpenEXR.File(header, {"RGB": rgb}) as exr:
                exr.write(tmp)
        else:
            encoded = display_encode(rgb, view)
            spec = oiio.ImageSpec(rgb.shape[1], rgb.shape[0], 3, oiio.UINT8)
            for key, value in (metadata or {}).items():
                spec.attribute(key, value)
            out = oiio.ImageOutput.create(tmp)
            if out is None or not out.open(tmp, spec):
                raise OutputError(f"{path}: cannot write PNG ({oiio.geterror() or 'no writer'})")
            ok = out.write_image(encoded)
            out.close()
            if not ok:
                raise OutputError(f"{path}: cannot write PNG ({oiio.geterror()})")
    return path


def read_exr(path: str | os.PathLike) -> np.ndarray:
    with OpenEXR.File(str(path)) as exr:
        channels = exr.channels()
        if "RGB" in channels:
            return np.asarray(channels["RGB"].pixels, dtype=np.float32)
        return np.stack([np.asarray(channels[c].pixels, dtype=np.float32) for c in "RGB"], axis=-1)
