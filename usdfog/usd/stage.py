"""Opening stages: the checks that turn USD's diagnostics into one-line errors."""

from __future__ import annotations

import os
import pathlib

from pxr import Sdf, Tf, Usd

from ..errors import InputError


def _first_line(exc: Exception) -> str:
    """The message of a Tf.ErrorException without its C++ location."""
    # The text looks like "Error in 'func' at line N in file F : 'message'".
    for line in str(exc).splitlines():
        line = line.strip()
        if line:
            return line.rsplit(" : ", 1)[-1].strip("'")
    return type(exc).__name__


def open_layer(path: str | os.PathLike, what: str = "stage") -> Sdf.Layer:
    """Open a USD layer read-only, or raise InputError naming the file."""
    path = pathlib.Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such {what} file")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a {what} file")
    if not os.access(path, os.R_OK):
        raise InputError(f"{path}: {what} file is not readable")
    if not Sdf.FileFormat.FindByExtension(path.suffix.lstrip(".")):
        raise InputError(f"{path}: not a USD file (unknown extension {path.suffix or '(none)'})")
    try:
        layer = Sdf.Layer.FindOrOpen(str(path))
    except Tf.ErrorException as exc:
        raise InputError(f"{path}: not a readable USD file ({_first_line(exc)})") from None
    if layer is None:
        raise InputError(f"{path}: not a readable USD file")
    return layer


def open_stage(path: str | os.PathLike, layers=()) -> Usd.Stage:
    """The stage at `path`, with `layers` as the strongest sublayers of an anonymous session layer
    (first is strongest). Payloads are loaded. Nothing is written to disk."""
    root = open_layer(path)
    session = Sdf.Layer.CreateAnonymous("usdfog-session")
    for extra in layers:
        session.subLayerPaths.append(open_layer(extra, "layer").identifier)
    try:
        return Usd.Stage.Open(root, session, Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        raise InputError(f"{path}: cannot compose the stage ({_first_line(exc)})") from None
