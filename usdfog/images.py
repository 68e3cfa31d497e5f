"""Image files: linear EXR (written through OpenImageIO, one header for the beauty and the AOVs), display-referred PNG through OpenColorIO, atomically."""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import pathlib

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import PyOpenColorIO as ocio
import scipy   # its submodules load on first use: commands that end early start without them

from . import jpeg, paths
from .errors import InputError, OutputError
from .outputs import atomic_path, check_writable

# Colour goes through one OCIO config: `--ocio-config`, else $OCIO, else OCIO's built-in CG config.
# usdfog renders in linear Rec.709 (UsdLux colours are Rec.709 primaries): the config's colour space
# that is the built-in one's SCENE_LINEAR. Display-referred values are the config's `--display`,
# else DISPLAY where it has one, else its default display, through `--view`, else DEFAULT_VIEW where
# that display has it, else the display's default view. Which of these the user chose is a Colour
# value that goes with the request (below); every conversion is given one.
BUILTIN_CONFIG = "ocio://cg-config-latest"
SCENE_LINEAR = "Linear Rec.709 (sRGB)"      # the built-in config's name for the rendering colour space
DISPLAY = "sRGB - Display"
DEFAULT_VIEW = "Un-tone-mapped"             # the plain sRGB encoding; "ACES 2.0 - SDR 100 nits (Rec.709)" tone-maps
OUTPUT_FORMATS = (".exr", ".png", ".jpg", ".jpeg", ".tif", ".tiff", ".dpx")


@dataclasses.dataclass(frozen=True)
class Colour:
    """The colour choice: the OCIO config (`--ocio-config`: a file or an ocio:// URI; None: $OCIO
    where the converting process has it, else the built-in), the display (`--display`; None: DISPLAY
    where the config has it, else its default) and the view (`--view`; None: DEFAULT_VIEW where the
    display has it, else its default). A plain value: the CLI makes one from its options (`chosen`
    checks it), and it travels with the request (FitJob.colour: to batch workers and the draw page's
    GL process; Problem.colour: to every comparison); no process keeps one in a global."""

    config: str | None = None
    display: str | None = None
    view: str | None = None


DEFAULT = Colour()      # $OCIO or the built-in config, its default display and view


def chosen(config: str | None = None, display_name: str | None = None, view: str | None = None) -> Colour:
    """The Colour of `--ocio-config`, `--display` and `--view`, checked now: an InputError names a
    config that cannot be read or has no linear Rec.709 space, or a display it does not have (a
    view: OutputError, as writing through it would fail)."""
    colour = Colour(config or None, display_name, None)
    if config:
        scene_linear(colour)
    if display_name is not None:
        displays = tuple(_config(colour).getDisplays())
        if display_name not in displays:
            source, where = config_source(colour)
            raise InputError(f"--display {display_name!r}: not a display of the OCIO config {source} ({where}: "
                             f"{', '.join(displays)})")
    if view is not None and view not in views(colour):
        raise OutputError(f"--view {view!r}: not a view of {display(colour)!r} ({', '.join(views(colour))})")
    return dataclasses.replace(colour, view=view)


def colour_used(colour: Colour = DEFAULT) -> dict[str, str]:
    """The config (and where it came from), display and view that display-referred values are in."""
    config, where = config_source(colour)
    return {"config": f"{config} ({where})", "display": display(colour), "view": colour.view or default_view(colour)}


def config_source(colour: Colour = DEFAULT) -> tuple[str, str]:
    """(the config `colour` uses, where it came from: --ocio-config, $OCIO or built-in)."""
    if colour.config:
        return colour.config, "--ocio-config"
    if os.environ.get("OCIO"):
        return os.environ["OCIO"], "$OCIO"
    return BUILTIN_CONFIG, "built-in"


def _config(colour: Colour = DEFAULT) -> ocio.Config:
    return _load(*config_source(colour))


MAX_CONFIG_BYTES = 16 << 20      # an OCIO config is YAML text: studio configs are tens of kilobytes


@functools.cache
def _load(name: str, where: str) -> ocio.Config:
    """The config `name` (a file, or an ocio:// URI); a file goes through the checks every file
    usdfog reads does (paths.check_file: a FIFO would block OCIO's reader) and must be UTF-8 text,
    as YAML is (OCIO hands back names that are not as bytes Python cannot decode). What OCIO logs
    while it reads goes into the error, not onto stderr."""
    def refused(problem: str) -> InputError:
        return InputError(f"OCIO config {name} ({where}): {' '.join(problem.split())[:200]}")

    if not name.startswith("ocio://"):
        try:
            paths.check_file(paths.library_path(name), "OCIO config")
        except InputError as exc:
            raise refused(str(exc).split(": ", 1)[-1]) from None
        except ValueError as exc:          # a file name that is not UTF-8
            raise refused(f"cannot be read ({exc})".replace(f"{os.path.abspath(name)}: ", "")) from None
        try:
            paths.read_text(paths.library_path(name), MAX_CONFIG_BYTES, "not an OCIO config")
        except OSError as exc:
            raise refused(f"cannot be read ({exc.strerror})") from None
        except ValueError as exc:
            raise refused(str(exc)) from None
    said: list[str] = []
    # A Python logging function only while OCIO reads: one left installed is called back during the
    # interpreter's teardown, which then never ends.
    ocio.SetLoggingLevel(ocio.LOGGING_LEVEL_WARNING)
    ocio.SetLoggingFunction(said.append)
    try:
        return ocio.Config.CreateFromFile(name if name.startswith("ocio://") else paths.library_path(name))
    except Exception as exc:       # OCIO's own exceptions, and what its bindings raise for bad text
        raise refused(f"cannot be read ({' '.join([str(exc), *said][:2])})") from None
    finally:
        ocio.ResetToDefaultLoggingFunction()
        ocio.SetLoggingLevel(ocio.LOGGING_LEVEL_NONE)


# OCIO's own log (a config key it does not know) is no error of the job's, and a line of it on
# stderr would break the one-line contract: _load folds what it says into its error.
ocio.SetLoggingLevel(ocio.LOGGING_LEVEL_NONE)


@functools.cache
def _builtin() -> ocio.Config:
    return ocio.Config.CreateFromFile(BUILTIN_CONFIG)


def as_config_space(builtin_name: str, colour: Colour = DEFAULT) -> str | None:
    """The config's name for a colour space of the built-in config (the same one by name, else the
    one OCIO identifies as equivalent), None where it has none."""
    config = _config(colour)
    if config.getColorSpace(builtin_name) is not None:
        return config.getColorSpace(builtin_name).getName()
    try:
        return ocio.Config.IdentifyBuiltinColorSpace(config, _builtin(), builtin_name) or None
    except ocio.Exception:
        return None


def scene_linear(colour: Colour = DEFAULT) -> str:
    """The config's linear Rec.709 colour space, which renders are in."""
    name = as_config_space(SCENE_LINEAR, colour)
    if name is None:
        config, where = config_source(colour)
        raise InputError(f"OCIO config {config} ({where}): has no linear Rec.709 colour space (usdfog renders "
                         f"in one; OCIO identifies none as the built-in {SCENE_LINEAR!r})")
    return name


def display(colour: Colour = DEFAULT) -> str:
    if colour.display is not None:
        return colour.display
    config = _config(colour)
    return DISPLAY if DISPLAY in config.getDisplays() else config.getDefaultDisplay()


def default_view(colour: Colour = DEFAULT) -> str:
    return DEFAULT_VIEW if DEFAULT_VIEW in views(colour) else _config(colour).getDefaultView(display(colour))


def image_size(path) -> tuple[int, int] | None:
    """(width, height) from an image file's header, None when it cannot be read."""
    try:
        image = oiio.ImageInput.open(paths.library_path(path))
    except ValueError:          # a name that is not UTF-8
        return None
    if image is None:
        oiio.geterror()
        return None
    spec = image.spec()
    image.close()
    return spec.width, spec.height


def is_colorspace(name: str, colour: Colour = DEFAULT) -> bool:
    """Whether the OCIO config knows the colour space `name`."""
    return _config(colour).getColorSpace(name) is not None


def views(colour: Colour = DEFAULT) -> tuple[str, ...]:
    """The views of the display (display()) in the OCIO config."""
    return tuple(_config(colour).getViews(display(colour)))


def _display_processor(colour: Colour, source: str | None = None):
    return _processor(_key(colour), source, False)


def _key(colour: Colour) -> tuple:
    """What a processor depends on: the config as found now ($OCIO may differ between processes),
    the display and the view as chosen."""
    return config_source(colour), colour.display, colour.view


@functools.cache
def _processor(key, source: str | None, inverse: bool):
    """A CPU processor from `source` (default: scene_linear()) to the display's view, or back; cached
    per config, display and view (`key`, _key's)."""
    (config_name, where), shown, view = key
    colour = Colour(config_name if where == "--ocio-config" else None, shown, view)
    config, shown = _config(colour), display(colour)
    view, source = view or default_view(colour), source or scene_linear(colour)
    if view not in config.getViews(shown):
        raise OutputError(f"--view {view!r}: not a view of {shown!r} ({', '.join(config.getViews(shown))})")
    transform = ocio.DisplayViewTransform(src=source, display=shown, view=view,
                                          direction=ocio.TRANSFORM_DIR_INVERSE if inverse else ocio.TRANSFORM_DIR_FORWARD)
    return config.getProcessor(transform).getDefaultCPUProcessor()


def display_encode(linear_rgb: np.ndarray, colour: Colour = DEFAULT) -> np.ndarray:
    """Scene-linear RGB -> display-referred RGB in [0, 1] for `colour`'s display and view."""
    pixels = np.ascontiguousarray(linear_rgb, dtype=np.float32).copy()
    _display_processor(colour).applyRGB(pixels)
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


# Output formats: EXR is scene-linear 32-bit float; the others display-referred, in these bits.
_DISPLAY_FORMATS = {".png": (oiio.UINT8, 8), ".jpg": (oiio.UINT8, 8), ".jpeg": (oiio.UINT8, 8),
                    ".tif": (oiio.UINT16, 16), ".tiff": (oiio.UINT16, 16), ".dpx": (oiio.UINT16, 10)}
REC709_CHROMATICITIES = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)   # R, G, B, white (D65) x, y


def _exr_spec(width: int, height: int, channels: list[str], metadata: dict | None,
              colour: Colour = DEFAULT) -> "oiio.ImageSpec":
    """The one EXR header every EXR usdfog writes has (the beauty and the AOV file alike): 32-bit
    float channels, zip, Rec.709 chromaticities, the colour space, and `metadata` (strings,
    numbers; 4x4 arrays as matrices in OpenEXR's layout, M[i][j] row-major: a row-vector matrix
    such as worldToCamera stores its translation in the last row)."""
    spec = oiio.ImageSpec(width, height, len(channels), oiio.FLOAT)
    spec.channelnames = tuple(channels)
    spec.attribute("compression", "zip")
    spec.attribute("chromaticities", oiio.TypeDesc("float[8]"), REC709_CHROMATICITIES)
    spec.attribute("oiio:ColorSpace", scene_linear(colour))
    _put_metadata(spec, metadata)
    return spec


def _put_metadata(spec, metadata: dict | None):
    for key, value in (metadata or {}).items():
        if isinstance(value, np.ndarray):
            # Read in C order whatever the array's strides (a transposed view is still row-major here).
            spec.attribute(key, oiio.TypeMatrix, tuple(float(v) for v in np.asarray(value).reshape(-1)))
        else:
            spec.attribute(key, value)


def _write(path: pathlib.Path, spec, pixels: np.ndarray):
    suffix = path.suffix.lower()
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(suffix.lstrip("."))
        if out is None or not out.open(str(tmp), spec):
            raise OutputError(f"{path}: cannot write ({oiio.geterror() or 'no writer for ' + suffix})")
        ok = out.write_image(pixels)
        out.close()
        if not ok:
            raise OutputError(f"{path}: cannot write ({oiio.geterror()})")


def write_image(path: str | os.PathLike, linear_rgb: np.ndarray, *, colour: Colour = DEFAULT,
                metadata: dict | None = None) -> pathlib.Path:
    """Write (H, W, 3) scene-linear RGB through OpenImageIO, atomically: EXR as linear 32-bit float
    with its chromaticities and colour space (_exr_spec), the other formats (OUTPUT_FORMATS)
    display-referred for `colour`'s display and view. `metadata`: attributes (strings, numbers; 4x4
    arrays as matrices, as EXR's worldToCamera and worldToNDC are)."""
    path = check_output(path)
    suffix = path.suffix.lower()
    rgb = np.ascontiguousarray(linear_rgb, dtype=np.float32)
    if suffix == ".exr":
        pixels, spec = rgb, _exr_spec(rgb.shape[1], rgb.shape[0], ["R", "G", "B"], metadata, colour)
    else:
        kind, bits = _DISPLAY_FORMATS[suffix]
        pixels, spec = display_encode(rgb, colour), oiio.ImageSpec(rgb.shape[1], rgb.shape[0], 3, kind)
        if bits != 8 * (2 if kind == oiio.UINT16 else 1):
            spec.attribute("oiio:BitsPerSample", bits)
        spec.attribute("oiio:ColorSpace", f"{display(colour)} / {colour.view or default_view(colour)}")
        _put_metadata(spec, metadata)
    _write(path, spec, pixels)
    return path


def write_exr_layers(path: pathlib.Path, channels: dict[str, np.ndarray], metadata: dict | None = None,
                     colour: Colour = DEFAULT) -> pathlib.Path:
    """Write the (H, W) float32 `channels` ("layer.R" ...: a multi-layer EXR) as one scanline part,
    atomically, with the header write_image gives the beauty (_exr_spec)."""
    names = list(channels)
    height, width = channels[names[0]].shape
    pixels = np.stack([np.asarray(channels[n], dtype=np.float32) for n in names], axis=-1)
    _write(path, _exr_spec(width, height, names, metadata, colour), np.ascontiguousarray(pixels))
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
    with OpenEXR.File(paths.library_path(path)) as exr:
        return _exr_rgb(exr.channels())


# -- target images ----------------------------------------------------------------------------------

DEFAULT_LDR_COLORSPACE = "sRGB Encoded Rec.709 (sRGB)"
CLIP_LEVEL = 250.0 / 255.0       # an LDR channel at or above this is taken as clipped
_CHROMATICITIES = {              # EXR chromaticities (red x, y) -> colour space (the built-in config's name)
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
    noise: float = 0.0               # estimated per-pixel noise of `display` before any rounding (noise_level)
    jpeg: "jpeg.Tables | None" = None   # a JPEG's quantisation tables and sampling (usdfog/jpeg.py)
    step: float = 0.0                # the file's quantisation step in `display` (1/255 for 8 bits); 0: none modelled

    @property
    def size(self) -> tuple[int, int]:
        return self.display.shape[1], self.display.shape[0]

    @property
    def error(self) -> float:
        """The standard deviation of a pixel's value against the truth: the noise and the rounding to
        `step` together. The rounding error of a value is uniform over a step and independent of the
        noise whenever the truth's place within a step is spread evenly over the image (the noise
        then moves a value across steps without changing that spread), so the two add in quadrature
        at every noise level: step^2/12 alone where the noise is small against a step."""
        return float(np.hypot(self.noise, self.step / np.sqrt(12.0)))


def _exr_colorspace(header: dict, colour: Colour) -> str | None:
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
                return as_config_space(name, colour) or name
    return None


MAX_TARGET_PIXELS = 1 << 28      # 16384 x 16384: larger targets are refused before their pixels are read


class _Unreadable(Exception):
    """What is wrong with a target image, to be worded by read_target."""


def check_target_file(path: pathlib.Path):
    """A regular, readable, non-empty file (a FIFO would block the reader)."""
    import stat

    try:
        info = path.stat()
    except FileNotFoundError:
        raise InputError(f"target image {path}: no such file") from None
    except OSError as exc:
        raise InputError(f"target image {path}: cannot read ({exc.strerror})") from None
    if stat.S_ISDIR(info.st_mode):
        raise InputError(f"target image {path}: is a directory")
    if not stat.S_ISREG(info.st_mode):
        raise InputError(f"target image {path}: is not a regular file")
    if not os.access(path, os.R_OK):
        raise InputError(f"target image {path}: is not readable")
    if info.st_size == 0:
        raise InputError(f"target image {path}: is empty")
    if not paths.is_utf8(path.name):     # paths.library_path gives any other path a form they can open
        raise InputError(f"target image {path}: the name is not UTF-8, which the image libraries cannot "
                         "be handed; rename it")


class _CStderr:
    """fd 1 and fd 2 redirected to an unlinked temporary file while image libraries run, so that what
    libpng, libjpeg or OpenEXR print there (C code, past Python's sys.stdout and sys.stderr; OpenEXR
    prints some warnings on stdout) becomes part of usdfog's own message instead of lines before it.
    `text` holds what they said once the block is left."""

    def __enter__(self):
        import io
        import sys
        import tempfile

        self.text = ""
        sys.stdout.flush()
        sys.stderr.flush()
        self._file = tempfile.TemporaryFile()
        self._saved = [os.dup(1), os.dup(2)]
        for fd in (1, 2):
            os.dup2(self._file.fileno(), fd)
        # Bindings print through Python's streams (pybind's print), which may not be fds 1 and 2.
        self._streams = (sys.stdout, sys.stderr)
        self._python = io.StringIO()
        sys.stdout = sys.stderr = self._python
        return self

    def __exit__(self, *exc):
        import sys

        sys.stdout, sys.stderr = self._streams
        for fd, saved in zip((1, 2), self._saved):
            os.dup2(saved, fd)
            os.close(saved)
        self._file.seek(0)
        self.text = self._file.read().decode(errors="replace") + self._python.getvalue()
        self._file.close()
        return False


def _reader_said(text: str, path: pathlib.Path) -> str:
    """A library's message as part of one line: without the file name (the line names it already),
    whitespace collapsed, at most 200 characters."""
    for name in {str(path), str(path.resolve()), os.path.abspath(path)}:
        text = text.replace(f'"{name}"', "").replace(f"'{name}'", "").replace(name, "")
    text = " ".join(text.replace("()", "").split()).replace("( ", "(").replace(" )", ")").strip(" :;,")
    return text[:200]


# Decoder messages that mean the pixels it returned are not the file's (libjpeg fills the rest grey).
_DAMAGED = ("premature end", "corrupt", "truncated", "read error", "not enough", "unexpected end", "crc error")
# ... but not libjpeg's note about bytes after the image data, common in files that decode whole.
_EXTRANEOUS = r"corrupt jpeg data: \d+ extraneous bytes before marker 0x[0-9a-f]+"


def _damaged(text: str) -> bool:
    import re

    return any(word in re.sub(_EXTRANEOUS, "", text.lower()) for word in _DAMAGED)


def _read_exr_pixels(path: pathlib.Path, colorspace: str, colour: Colour):
    try:
        with OpenEXR.File(paths.library_path(path), header_only=True) as exr:
            low, high = (np.asarray(v, dtype=np.int64) for v in exr.header()["dataWindow"])
        width, height = (high - low + 1).tolist()
        if width < 1 or height < 1 or width * height > MAX_TARGET_PIXELS:
            raise _Unreadable(f"{width}x{height} pixels is not a size usdfog reads (at most {MAX_TARGET_PIXELS} pixels)")
    except (TypeError, KeyError, ValueError):
        pass   # no header-only reading, or an unusual header: the full read below says what is wrong
    with OpenEXR.File(paths.library_path(path)) as exr:
        header = exr.header()
        channels = exr.channels()
        pixels = _exr_rgb(channels)
        if pixels is None:
            names = ", ".join(channels)
            raise _Unreadable(f"no RGB or Y channels ({names[:120]})")
    source = colorspace or _exr_colorspace(header, colour) or scene_linear(colour)
    return pixels, source, np.zeros(pixels.shape[:2], dtype=bool), None, 0.0


def _read_ldr_pixels(path: pathlib.Path, colorspace: str, colour: Colour):
    oiio.geterror()                      # a stale message from an earlier call must not be this file's
    image = oiio.ImageInput.open(paths.library_path(path))
    if image is None:
        raise _Unreadable(f"cannot read ({oiio.geterror() or 'unknown format'})")
    try:
        spec = image.spec()
        if spec.width < 1 or spec.height < 1 or spec.width * spec.height > MAX_TARGET_PIXELS:
            raise _Unreadable(f"{spec.width}x{spec.height} pixels is not a size usdfog reads "
                              f"(at most {MAX_TARGET_PIXELS} pixels)")
        if spec.nchannels < 1:
            raise _Unreadable("has no channels")
        jpeg = image.format_name() == "jpeg"
        subsampling = spec.get_string_attribute("jpeg:subsampling") or ("4:2:0" if jpeg else None)
        data = image.read_image(format=oiio.FLOAT)
        error = image.geterror() if image.has_error else ""
    finally:
        image.close()
    if data is None:
        raise _Unreadable(f"cannot read pixels ({error or oiio.geterror() or 'the decoder failed'})")
    if error and (_damaged(error) or "extraneous bytes" not in error.lower()):
        raise _Unreadable(f"is damaged ({error})")
    data = np.asarray(data, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    pixels = np.repeat(data[..., :1], 3, -1) if spec.nchannels < 3 else data[..., :3]
    integer = spec.format.basetype in (oiio.UINT8, oiio.UINT16, oiio.UINT32, oiio.INT8, oiio.INT16)
    clipped = (pixels >= CLIP_LEVEL).any(axis=-1) if integer else np.zeros(pixels.shape[:2], bool)
    # An integer file's values are whole steps of 1/(2^bits - 1). A JPEG's rounding and noise are
    # jpeg.py's model (the noise went into the coefficients), so it has none here.
    bits = {oiio.UINT8: 8, oiio.INT8: 7, oiio.UINT16: 16, oiio.INT16: 15, oiio.UINT32: 32}.get(spec.format.basetype)
    step = 1.0 / (2 ** bits - 1) if integer and bits and not jpeg else 0.0
    return pixels, colorspace or as_config_space(DEFAULT_LDR_COLORSPACE, colour) or DEFAULT_LDR_COLORSPACE, clipped, subsampling, step


def read_target(path: str | os.PathLike, colorspace: str = "", colour: Colour = DEFAULT) -> Target:
    """Read a target image and bring it to the display encoding renders are compared in (`colour`'s).

    A file that is missing, not a regular file, empty, damaged (a truncated PNG, EXR or JPEG:
    libjpeg returns a truncated file's missing rows grey without failing), all black, non-finite or
    in an unknown colour space is an InputError naming it; what the decoders print on stderr is
    folded into that one line."""
    path = pathlib.Path(path)
    check_target_file(path)
    hdr = path.suffix.lower() == ".exr"
    c_stderr = _CStderr()
    try:
        with c_stderr:
            pixels, source, clipped, subsampling, step = (_read_exr_pixels if hdr else _read_ldr_pixels)(path, colorspace, colour)
    except (InputError, KeyboardInterrupt):
        raise
    except _Unreadable as exc:
        said = _reader_said(c_stderr.text, path)
        raise InputError(f"target image {path}: {_reader_said(str(exc), path)}{f'; {said}' if said else ''}") from None
    except Exception as exc:  # OpenEXR raises plain exceptions for damaged files
        said = _reader_said(c_stderr.text, path)
        why = _reader_said(str(exc), path) or type(exc).__name__
        raise InputError(f"target image {path}: cannot read ({why}){f'; {said}' if said else ''}") from None
    said = _reader_said(c_stderr.text, path)
    # What a decoder says about a file that read whole (an sRGB profile note, extraneous bytes
    # after the image) is dropped: a warning line would break the one-line contract of a later error.
    if said and _damaged(said):
        raise InputError(f"target image {path}: is damaged or truncated ({said})")
    if not np.isfinite(pixels).all():
        raise InputError(f"target image {path}: contains non-finite pixel values")
    if not (pixels > 0).any():
        raise InputError(f"target image {path}: is all black")
    if not _config(colour).getColorSpace(source):
        config, where = config_source(colour)
        raise InputError(f"target image {path}: unknown colour space {source!r} (a colour space of the OCIO "
                         f"config {config} ({where}), e.g. {scene_linear(colour)!r})")
    display = np.ascontiguousarray(pixels, dtype=np.float32).copy()
    try:
        processor = _display_processor(colour, source)
    except ocio.Exception as exc:
        raise InputError(f"target image {path}: cannot convert colour space {source!r} to the display "
                         f"({' '.join(str(exc).split())[:160]})") from None
    processor.applyRGB(display)
    # The file's steps are steps of the display only where the colour conversion leaves its values as
    # they are (an sRGB file against the sRGB display, to the processor's float precision: 0.001 of a
    # step); elsewhere they are not one size (step 0: the fit's floor for 8-bit targets stands in).
    if step and np.abs(display - pixels).max() > 0.01 * step:
        step = 0.0
    display = np.clip(display, 0.0, 1.0)
    tables = jpeg.read_tables(path) if subsampling is not None else None
    return Target(str(path), display, clipped, source, hdr, subsampling, noise_level(display, clipped, step), tables,
                  step)


def noise_level(display: np.ndarray, clipped: np.ndarray | None = None, step: float = 0.0) -> float:
    """The standard deviation of the per-pixel noise in a display-referred image, before any rounding
    to `step` (Target.error adds the rounding): Immerkaer's estimator made robust. The image goes
    through the 3x3 mask [1 -2 1; -2 4 -2; 1 -2 1], which cancels every locally planar or quadratic
    image and keeps white noise with gain 6. Unclipped pixels, the median over the channels. 0 for a
    clean render.

    Without a step, the median absolute response (0.6745 sigma for Gaussian noise), so that edges and
    glow cores do not count. With one (an integer file's values, whole steps), the responses are whole
    steps too and rounding's error is in them: the median of such values is off by up to half a step
    (an 8-bit image of 1/255 noise read 0.988/255), so the scale is their variance within
    NOISE_TRIM of a robust first guess (the steps' interquartile range, read as grouped data), which
    is the noise's plus the rounding's white part. Where the noise is small against a step, the
    rounding of neighbouring pixels of a smooth image is one error (no mask sees it): its white part
    is 1 - _rounding_shared of step^2/12, and the noise is what solves that sum."""
    mask = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])
    if min(display.shape[:2]) < 3:
        return 0.0
    keep = np.ones(display.shape[:2], bool) if clipped is None else ~scipy.ndimage.binary_dilation(clipped, iterations=1)
    keep = keep[1:-1, 1:-1]
    if not keep.any():
        return 0.0
    levels = []
    for c in range(display.shape[2]):
        response = scipy.ndimage.correlate(display[..., c].astype(np.float64), mask, mode="nearest")[1:-1, 1:-1][keep]
        if step:
            levels.append(_rounded_level(response / step) * step)
        else:
            levels.append(np.median(np.abs(response)) / (0.6745 * 6.0))
    return float(np.median(levels))


NOISE_TRIM = 4.0        # robust sigmas of the mask's response that count towards its variance (edges beyond)


def _grouped_quantile(values: np.ndarray, counts: np.ndarray, p: float) -> float:
    """Quantile p of whole numbers read as grouped data: each value spread over [value - 1/2, value + 1/2]."""
    cdf = np.cumsum(counts) / counts.sum()
    i = int(np.searchsorted(cdf, p))
    below = cdf[i - 1] if i else 0.0
    return float(values[i] - 0.5 + (p - below) * counts.sum() / counts[i])


def _rounded_level(steps: np.ndarray) -> float:
    """The noise before rounding, in steps, from the mask's responses in steps (whole numbers)."""
    steps = np.rint(steps)
    values, counts = np.unique(steps, return_counts=True)
    guess = max((_grouped_quantile(values, counts, 0.75) - _grouped_quantile(values, counts, 0.25))
                / 1.349, 0.5)
    t = NOISE_TRIM
    # A Gaussian's variance within +-t of its sigma, as a share of the whole.
    share = 1.0 - 2.0 * t * np.exp(-t * t / 2) / np.sqrt(2 * np.pi) / math.erf(t / np.sqrt(2))
    inside = np.abs(steps) <= t * guess
    white = np.sqrt(np.mean(steps[inside] ** 2) / share) / 6.0          # noise and rounding's white part
    excess = lambda s: s * s + (1.0 - _rounding_shared(s)) / 12.0 - white * white
    if excess(0.0) >= 0.0:
        return 0.0
    return float(scipy.optimize.brentq(excess, 0.0, white + 1.0))


def _rounding_shared(noise: float) -> float:
    """The correlation of the rounding errors of two pixels of one value, each with its own Gaussian
    noise (in steps), over values spread evenly within a step: the rounding error's Fourier series
    (a sawtooth, coefficient 1/(pi k)) through both noises' characteristic functions."""
    k = np.arange(1, 64)
    return float(np.sum(6.0 / (np.pi * k) ** 2 * np.exp(-(2.0 * np.pi * k * noise) ** 2)))


def display_decode(display_rgb: np.ndarray, colour: Colour = DEFAULT) -> np.ndarray:
    """Display-referred RGB back to scene-linear (the inverse of `display_encode` below its clip)."""
    pixels = np.ascontiguousarray(display_rgb, dtype=np.float32).copy()
    _processor(_key(colour), None, True).applyRGB(pixels)
    return pixels


def light_colour_space(name: str, colour: Colour = DEFAULT) -> str | None:
    """The config's colour space for a USD colour space name (UsdColorSpaceAPI's `colorSpace:name`:
    one of the config's own names, or of OCIO's built-in config such as lin_ap1_scene for ACEScg,
    identified in `colour`'s config as scene_linear is); None where the config has none such."""
    return as_config_space(name, colour)


def convert_rgb(rgb, source: str, target: str, colour: Colour = DEFAULT) -> tuple[float, float, float]:
    """One linear RGB triple from `colour`'s config's colour space `source` to `target`."""
    processor = _config(colour).getProcessor(source, target).getDefaultCPUProcessor()
    return tuple(float(c) for c in processor.applyRGB([float(c) for c in rgb]))
