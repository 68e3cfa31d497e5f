"""Image files: linear EXR through OpenEXR, display-referred PNG through OpenColorIO, atomically."""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import PyOpenColorIO as ocio
from scipy import ndimage

from .errors import InputError, OutputError
from .outputs import atomic_path, check_writable

OCIO_CONFIG = "ocio://cg-config-latest"     # OCIO's built-in CG config
SCENE_LINEAR = "Linear Rec.709 (sRGB)"      # the rendering colour space: UsdLux colours are Rec.709 primaries
DISPLAY = "sRGB - Display"
DEFAULT_VIEW = "Un-tone-mapped"             # the plain sRGB encoding; "ACES 2.0 - SDR 100 nits (Rec.709)" tone-maps
OUTPUT_FORMATS = (".exr", ".png")


@functools.cache
def _config() -> ocio.Config:
    return ocio.Config.CreateFromFile(OCIO_CONFIG)


def views() -> tuple[str, ...]:
    """The views of the sRGB display in the OCIO config."""
    return tuple(_config().getViews(DISPLAY))


@functools.cache
def _display_processor(view: str, source: str = SCENE_LINEAR):
    config = _config()
    if view not in config.getViews(DISPLAY):
        raise OutputError(f"--view {view!r}: not a view of {DISPLAY!r} ({', '.join(config.getViews(DISPLAY))})")
    transform = ocio.DisplayViewTransform(src=source, display=DISPLAY, view=view)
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
    check_writable(path)
    return path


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


def _exr_rgb(channels: dict) -> np.ndarray | None:
    """RGB (H, W, 3) float32 from OpenEXR channels: RGB(A) interleaved, R G B, or Y; None if none."""
    for name in ("RGB", "RGBA"):
        if name in channels:
            return np.asarray(channels[name].pixels, dtype=np.float32)[..., :3]
    if all(c in channels for c in "RGB"):
        return np.stack([np.asarray(channels[c].pixels, dtype=np.float32) for c in "RGB"], axis=-1)
    if "Y" in channels:
        return np.repeat(np.asarray(channels["Y"].pixels, dtype=np.float32)[..., None], 3, axis=-1)
    return None


def read_exr(path: str | os.PathLike) -> np.ndarray:
    with OpenEXR.File(str(path)) as exr:
        return _exr_rgb(exr.channels())


# -- target images ----------------------------------------------------------------------------------

DEFAULT_LDR_COLORSPACE = "sRGB Encoded Rec.709 (sRGB)"
CLIP_LEVEL = 250.0 / 255.0       # an LDR channel at or above this is taken as clipped
_CHROMATICITIES = {              # EXR chromaticities (red x, y) -> colour space
    (0.64, 0.33): SCENE_LINEAR,
    (0.7347, 0.2653): "ACES2065-1",
    (0.713, 0.293): "ACEScg",
}


@dataclasses.dataclass(frozen=True)
class Target:
    path: str
    display: np.ndarray          # (H, W, 3) display-referred RGB in [0, 1], as `display_encode` gives
    clipped: np.ndarray          # (H, W) bool: a channel at the format's ceiling (LDR sources only)
    colorspace: str
    hdr: bool
    subsampling: str | None = None   # a JPEG's chroma layout ("4:2:0", ...); None for other files
    noise: float = 0.0               # estimated per-pixel noise of `display` (noise_level)

    @property
    def size(self) -> tuple[int, int]:
        return self.display.shape[1], self.display.shape[0]


def _exr_colorspace(header: dict) -> str | None:
    for key in ("colorSpace", "oiio:ColorSpace", "colorspace"):
        value = header.get(key)
        if isinstance(value, bytes):
            value = value.decode(errors="replace")
        if isinstance(value, str) and value:
            return value
    chroma = header.get("chromaticities")
    if chroma is not None:
        red = tuple(round(float(c), 4) for c in list(chroma)[:2])
        for key, name in _CHROMATICITIES.items():
            if abs(red[0] - key[0]) < 2e-3 and abs(red[1] - key[1]) < 2e-3:
                return name
    return None


def read_target(path: str | os.PathLike, colorspace: str = "", view: str = DEFAULT_VIEW) -> Target:
    """Read a target image and bring it to the display encoding renders are compared in."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputError(f"target image {path}: {'is a directory' if path.is_dir() else 'no such file'}")
    hdr = path.suffix.lower() == ".exr"
    try:
        if hdr:
            with OpenEXR.File(str(path)) as exr:
                header = exr.header()
                pixels = _exr_rgb(exr.channels())
                if pixels is None:
                    raise InputError(f"target image {path}: no RGB or Y channels ({', '.join(exr.channels())})")
            source = colorspace or _exr_colorspace(header) or SCENE_LINEAR
            clipped = np.zeros(pixels.shape[:2], dtype=bool)
            subsampling = None
        else:
            image = oiio.ImageInput.open(str(path))
            if image is None:
                raise InputError(f"target image {path}: cannot read ({oiio.geterror() or 'unknown format'})")
            spec = image.spec()
            subsampling = spec.get_string_attribute("jpeg:subsampling") or (
                "4:2:0" if image.format_name() == "jpeg" else None)
            data = image.read_image(format=oiio.FLOAT)
            image.close()
            if data is None:
                raise InputError(f"target image {path}: cannot read pixels ({oiio.geterror()})")
            data = np.asarray(data, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
            pixels = np.repeat(data[..., :1], 3, -1) if spec.nchannels < 3 else data[..., :3]
            integer = spec.format.basetype in (oiio.UINT8, oiio.UINT16, oiio.UINT32, oiio.INT8, oiio.INT16)
            clipped = (pixels >= CLIP_LEVEL).any(axis=-1) if integer else np.zeros(pixels.shape[:2], bool)
            source = colorspace or DEFAULT_LDR_COLORSPACE
    except InputError:
        raise
    except Exception as exc:  # OpenEXR raises plain exceptions for damaged files
        raise InputError(f"target image {path}: cannot read ({' '.join(str(exc).split())[:200]})") from None
    if not np.isfinite(pixels).all():
        raise InputError(f"target image {path}: contains non-finite pixel values")
    if not (pixels > 0).any():
        raise InputError(f"target image {path}: is all black")
    if not _config().getColorSpace(source):
        raise InputError(f"target image {path}: unknown colour space {source!r} (an OCIO CG-config name, "
                         f"e.g. {SCENE_LINEAR!r} or {DEFAULT_LDR_COLORSPACE!r})")
    display = np.ascontiguousarray(pixels, dtype=np.float32).copy()
    _display_processor(view, source).applyRGB(display)
    display = np.clip(display, 0.0, 1.0)
    return Target(str(path), display, clipped, source, hdr, subsampling, noise_level(display, clipped))


def noise_level(display: np.ndarray, clipped: np.ndarray | None = None) -> float:
    """The standard deviation of the per-pixel noise in a display-referred image, Immerkaer's
    estimator made robust: the image through the 3x3 mask [1 -2 1; -2 4 -2; 1 -2 1], which cancels
    every locally planar or quadratic image and keeps white noise with gain 6, then the median
    absolute response (0.6745 sigma for Gaussian noise) instead of the mean, so that edges and glow
    cores do not count. Unclipped pixels, the median over the channels. 0 for a clean render, about
    0.3/255 or less for 8-bit quantisation alone (many responses are exactly 0)."""
    mask = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])
    if min(display.shape[:2]) < 3:
        return 0.0
    keep = np.ones(display.shape[:2], bool) if clipped is None else ~ndimage.binary_dilation(clipped, iterations=1)
    keep = keep[1:-1, 1:-1]
    if not keep.any():
        return 0.0
    levels = []
    for c in range(display.shape[2]):
        response = ndimage.correlate(display[..., c].astype(np.float64), mask, mode="nearest")[1:-1, 1:-1]
        levels.append(np.median(np.abs(response[keep])) / (0.6745 * 6.0))
    return float(np.median(levels))


@functools.cache
def _linearize_processor(view: str):
    transform = ocio.DisplayViewTransform(src=SCENE_LINEAR, display=DISPLAY, view=view,
                                          direction=ocio.TRANSFORM_DIR_INVERSE)
    return _config().getProcessor(transform).getDefaultCPUProcessor()


def display_decode(display_rgb: np.ndarray, view: str = DEFAULT_VIEW) -> np.ndarray:
    """Display-referred RGB back to scene-linear (the inverse of `display_encode` below its clip)."""
    pixels = np.ascontiguousarray(display_rgb, dtype=np.float32).copy()
    _linearize_processor(view).applyRGB(pixels)
    return pixels
