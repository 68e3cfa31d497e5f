"""Opening stages: the checks that turn USD's diagnostics into one-line errors.

USD reports what it cannot compose (a missing or garbage sublayer, a reference or payload to
nothing, a cycle) as warnings on stderr and composes the rest. For usdfog those are input errors:
stages are opened inside a Tf.DiagnosticTrap, so nothing of USD's reaches the terminal raw, and the
first composition error becomes an InputError naming the layer and the arc.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import re

from pxr import Ar, Sdf, Tf, Usd

from .. import paths
from ..errors import InputError, UsageError, UsdFogError


def _first_line(exc: Exception) -> str:
    """The message of a Tf.ErrorException without its C++ location."""
    # The text looks like "Error in 'func' at line N in file F : 'message'".
    for line in str(exc).splitlines():
        line = line.strip()
        if line:
            return line.rsplit(" : ", 1)[-1].strip("'")
    return type(exc).__name__


def one_line(text: str) -> str:
    return " ".join(str(text).split())


def _without(text: str, path) -> str:
    """USD's message about `path` without the path itself (the error line names it once, first)."""
    real = os.path.realpath(path)
    for name in {str(path), real, os.path.basename(str(path))}:
        for quoted in (f"@{name}@", f"<{name}>", f"'{name}'"):
            text = text.replace(quoted, "the file" if quoted.startswith("<") else "the stage")
    text = re.sub(r",?\s*@anon:[^@]*@", "", text)
    # A path USD names twice (an arc's layer as @x@ and then <x>, a cycle's prim) is named once.
    seen = set()

    def once(match):
        path = match.group(2)
        if path in seen:
            return "it"
        seen.add(path)
        return match.group(0)
    return re.sub(r"(@|<|the stage<)(/[^@<>\s]+)[@>]", once, text)


@contextlib.contextmanager
def quiet():
    """USD's diagnostics trapped and dropped: callers turn what matters into errors of their own."""
    with Tf.DiagnosticTrap() as trap:
        try:
            yield trap
        finally:
            trap.Clear()


def check_readable(path: pathlib.Path, what: str):
    """A regular, readable file, or an InputError naming it (paths.check_file)."""
    paths.check_file(path, what)


def resolve(path: str | os.PathLike | None) -> pathlib.Path | None:
    """The file an identifier names, as usdview finds it: the path itself where it exists, else what
    the asset resolver makes of it (the default resolver's search paths, PXR_AR_DEFAULT_SEARCH_PATH,
    for a relative path that is not ./ or ../ anchored), else the path as given (its errors name it)."""
    if path is None or os.path.lexists(path):
        return None if path is None else pathlib.Path(path)
    if not paths.is_utf8(os.path.abspath(path)):   # no asset resolver can be asked about it
        return pathlib.Path(path)
    with quiet():
        resolved = str(Ar.GetResolver().Resolve(str(path)))
    return pathlib.Path(resolved) if resolved else pathlib.Path(path)


def open_layer(path: str | os.PathLike, what: str = "stage") -> Sdf.Layer:
    """Open a USD layer read-only, or raise InputError naming the file."""
    path = pathlib.Path(path)
    check_readable(path, what)
    if not path.suffix.lstrip(".") or not Sdf.FileFormat.FindByExtension(path.suffix.lstrip(".")):
        raise InputError(f"{path}: not a USD file (unknown extension {path.suffix or '(none)'})")
    with quiet():
        try:
            layer = Sdf.Layer.FindOrOpen(str(path)) if paths.is_utf8(os.path.abspath(path)) else _alias(path)
        except Tf.ErrorException as exc:
            raise InputError(f"{path}: not a readable USD file ({_without(_first_line(exc), path)})") from None
    if layer is None:
        raise InputError(f"{path}: not a readable USD file")
    return layer


# -- file names that are not UTF-8 (usdfog/paths.py) -------------------------------------------------
# A layer whose path is not UTF-8 opens under a stand-in identifier that USD can take and that
# anchors the layer's relative asset paths where the file is: its folder as paths.library_folder
# gives it, and its name, where that is not UTF-8 either, with U+FFFD for each byte that is not (the
# layer is then an in-memory copy of the file under that identifier, read afresh at each open).
# Messages and records name the real file (`named`).

_ALIASES: dict[str, tuple[str, Sdf.Layer]] = {}   # stand-in identifier -> (real path, in-memory layer)


def _alias(path: pathlib.Path) -> Sdf.Layer | None:
    """The layer at `path`, whose path is not UTF-8, under its stand-in identifier (above)."""
    folder, name = os.path.split(os.path.abspath(path))
    if paths.is_utf8(name):
        return Sdf.Layer.FindOrOpen(paths.library_path(path))
    identifier = f"{paths.library_folder(folder)}/{paths.utf8_name(name)}"
    # New refuses an identifier the registry has (a real file of that name, opened): not one to read into.
    layer = _ALIASES[identifier][1] if identifier in _ALIASES else Sdf.Layer.New(
        Sdf.FileFormat.FindByExtension(path.suffix.lstrip(".")), identifier)
    if layer is None or not layer.Import(os.fsencode(os.path.abspath(path))):
        return None
    _ALIASES[identifier] = (os.path.abspath(path), layer)   # kept alive: USD's registry holds layers weakly
    return layer


def named(identifier: str) -> str:
    """A layer's identifier or path as messages and records name it: a stand-in's real path, else
    itself."""
    if identifier in _ALIASES:
        return _ALIASES[identifier][0]
    return paths.real(identifier)


def reload(layer: Sdf.Layer) -> None:
    """The layer as its file is now (a stand-in: read again), dropping edits in memory."""
    if layer.identifier in _ALIASES:
        layer.Import(os.fsencode(_ALIASES[layer.identifier][0]))
    else:
        layer.Reload(force=True)


SIDECAR = ".patterns.usda"     # the pattern commands' layer beside a stage: <stem>.patterns.usda


def sidecar_path(stage_path: str | os.PathLike) -> pathlib.Path:
    """The layer `usdfog pattern` writes beside a stage unless told otherwise, which every command
    that opens the stage composes (the weakest of its extra layers) where it exists."""
    path = pathlib.Path(stage_path)
    return path.with_name(path.name.rsplit(".", 1)[0] + SIDECAR)


def _resolved(layer: Sdf.Layer, asset: str) -> str | None:
    """The file an asset path of `layer` names, as composition finds it (anchored to the layer,
    then the resolver), None where it names none."""
    with quiet():
        return str(Ar.GetResolver().Resolve(Sdf.ComputeAssetPathRelativeToLayer(layer, asset))) or None


def composed_files(layers, held: list | None = None) -> dict[str, str]:
    """Every file that the layers compose, at any depth (sublayers, references and payloads, in
    every variant), real path -> identifier, each checked as a file first (paths.check_file: a
    FIFO among them would block USD's reader for good): an InputError names it and the layer that
    composes it. A file that is missing or does not open is left to the composition, which names
    it. The layers opened here go into `held`, where given: while they are held, composition finds
    them in USD's registry instead of reading them again."""
    found, todo = {}, list(layers)
    for layer in todo:
        found[os.path.realpath(named(layer.realPath or layer.identifier))] = layer.identifier
    while todo:
        layer = todo.pop()
        for asset in layer.GetCompositionAssetDependencies():
            resolved = _resolved(layer, asset) if asset else None
            if resolved is None or not os.path.lexists(resolved):
                continue
            real = os.path.realpath(named(resolved))
            if real in found:
                continue
            try:
                paths.check_file(resolved, "layer")
            except InputError as exc:
                raise InputError(f"{named(layer.realPath or layer.identifier)}: composes "
                                 f"{str(exc).replace(resolved, named(resolved))}") from None
            with quiet():
                try:
                    opened = Sdf.Layer.FindOrOpen(resolved)
                except Tf.ErrorException:
                    opened = None
            found[real] = resolved
            if opened is not None:
                todo.append(opened)
                if held is not None:
                    held.append(opened)
    return found


def stage_files(path: str | os.PathLike, layers=()) -> set[str]:
    """The real paths of the files a stage opened with `layers` (and its sidecar) would compose, as
    far as they can be read: what cannot be is left out (opening the stage will name it). For a
    batch's checks before any shot runs, so at layer level only: no prim is composed."""
    found = {os.path.realpath(p) for p in (path, *layers)}
    side = sidecar_path(path)
    if side.exists():
        found.add(os.path.realpath(side))
    opened = []
    for name in (path, *layers, *([side] if side.exists() else [])):
        try:
            opened.append(open_layer(name))
        except UsdFogError:
            continue
    try:
        found.update(composed_files(opened))
    except UsdFogError:
        pass
    return found


def open_stage(path: str | os.PathLike, layers=(), sidecar: bool = True) -> Usd.Stage:
    """The stage at `path`, with `layers` as the strongest sublayers of an anonymous session layer
    (first is strongest), then its sidecar where it exists and `sidecar` (sidecar_path). Payloads
    are loaded. Nothing is written to disk. A stage that does not compose whole (composition
    errors) is an InputError."""
    root = open_layer(path)
    session = Sdf.Layer.CreateAnonymous("usdfog-session")
    opened = [root]        # held: USD's registry keeps a layer only while someone holds it
    for extra in layers:
        opened.append(open_layer(extra, "layer"))
        identifier = opened[-1].identifier
        if identifier in session.subLayerPaths or identifier == root.identifier:
            raise UsageError(f"--layer {extra}: given twice (or it is the stage)")
        session.subLayerPaths.append(identifier)
    side = sidecar_path(path)
    if sidecar and side.exists() and os.path.realpath(side) not in {os.path.realpath(p) for p in layers}:
        opened.append(open_layer(side, "pattern layer"))
        session.subLayerPaths.append(opened[-1].identifier)
    composed_files(opened, held=opened)
    with quiet():
        try:
            stage = Usd.Stage.Open(root, session, Usd.Stage.LoadAll)
        except Tf.ErrorException as exc:
            raise InputError(f"{path}: cannot compose the stage ({_without(_first_line(exc), path)})") from None
        errors = stage.GetCompositionErrors()
    if errors:
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise InputError(f"{path}: does not compose: {_without(one_line(errors[0]), path)}{more}")
    return stage


def used_files(stage: Usd.Stage) -> dict[str, str]:
    """Every file the stage composes (root, sublayers, references, payloads, at any depth, and the
    session layer's), real path -> the layer's identifier."""
    with quiet():
        layers = stage.GetUsedLayers()
    return {os.path.realpath(named(layer.realPath)): layer.identifier for layer in layers if layer.realPath}
