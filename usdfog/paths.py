"""File names that are not UTF-8, and the C++ libraries that are handed paths as UTF-8 text.

A Latin-1 file system gives names with bytes such as 0xff that are not UTF-8; Python holds them in
str as surrogates ("\\udcff"), and the Python bindings of USD, OpenImageIO and OpenEXR cannot encode
those. `library_path` gives such a path as they can open it: the folder through a descriptor open on
it, /proc/self/fd/N (Linux), where the folder's name is not UTF-8, and the name as it is. A name
that is not UTF-8 itself has no such form: USD reads those layers through a stand-in
(usd/stage.py), and usdfog's temporary files are given UTF-8 names (outputs.py). Messages name the
real path; the CLI prints it escaped.
"""

from __future__ import annotations

import os
import stat

_FOLDERS: dict[str, int] = {}       # a folder whose name is not UTF-8 -> an O_PATH descriptor open on it


def is_utf8(path: str | os.PathLike) -> bool:
    """Whether a library can be handed this path as UTF-8 text (its bytes are UTF-8)."""
    try:
        os.fsencode(path).decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def utf8_name(name: str) -> str:
    """`name` with U+FFFD for each byte that is not UTF-8."""
    return os.fsencode(name).decode("utf-8", "replace")


def printable(path: str | os.PathLike) -> str:
    """`path` as UTF-8 text for a record that is read, not opened (an image header): each byte that
    is not UTF-8 escaped as \\xNN, as the CLI prints it."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


def library_folder(folder: str) -> str:
    """`folder` (absolute) as UTF-8 text that names it: itself, or /proc/self/fd/N. The descriptor
    stays open for the process: layers read through it keep their identifiers."""
    if is_utf8(folder):
        return folder
    if folder not in _FOLDERS:
        _FOLDERS[folder] = os.open(folder, os.O_PATH | os.O_DIRECTORY | os.O_CLOEXEC)
    return f"/proc/self/fd/{_FOLDERS[folder]}"


def library_path(path: str | os.PathLike) -> str:
    """`path` as a C++ library can open it (module docstring); ValueError where its name itself is
    not UTF-8."""
    path = os.path.abspath(path)
    if is_utf8(path):
        return path
    folder, name = os.path.split(path)
    if not is_utf8(name):
        raise ValueError(f"{path}: the name is not UTF-8")
    return f"{library_folder(folder)}/{name}"


def real(path: str) -> str:
    """A path that library_path (or a stand-in) gave, as the file system names it."""
    for folder, fd in _FOLDERS.items():
        prefix = f"/proc/self/fd/{fd}/"
        if path.startswith(prefix):
            return f"{folder}/{path[len(prefix):]}"
    return path


def check_file(path: str | os.PathLike, what: str, error=None):
    """A regular, readable file, or `error` (usdfog.errors.InputError by default) naming it: a FIFO
    or a device would block its reader (or never end), a directory is not a file. Every file usdfog
    reads by path goes through this first: stages and their layers, manifests, OCIO configs."""
    if error is None:
        from .errors import InputError as error
    article = "an" if what[:1].lower() in "aeiou" or what.startswith("OCIO") else "a"
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise error(f"{path}: no such {what} file") from None
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} file ({exc.strerror})") from None
    if stat.S_ISDIR(mode):
        raise error(f"{path}: is a directory, not {article} {what} file")
    if not stat.S_ISREG(mode):
        raise error(f"{path}: is not a regular file ({article} {what} file must be one)")
    if not os.access(path, os.R_OK):
        raise error(f"{path}: {what} file is not readable")


def read_text(path: str | os.PathLike, limit: int, too_large: str) -> str:
    """A file usdfog reads whole (a manifest, an OCIO config) as UTF-8 text of at most `limit` bytes:
    OSError where it cannot be read; ValueError with the problem where it is larger ("larger than N
    MiB; `too_large`") or not UTF-8 ("not UTF-8 text (byte N)"): each caller names the file its way."""
    with open(path, "rb") as f:
        data = f.read(limit + 1)      # one byte more says "larger" without reading a huge file
    if len(data) > limit:
        raise ValueError(f"larger than {limit >> 20} MiB; {too_large}")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 text (byte {exc.start})") from None
