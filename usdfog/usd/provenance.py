"""Reading back what a fit layer records about how it was made (write.provenance writes it): for
`usdfog batch --resume`, which inputs, with which content hashes, and whether a shot lists it; for
`usdfog blender`, the fit a stage composes (which scattering its values are for)."""

from __future__ import annotations

import os
import pathlib

from pxr import Sdf, Tf

from .. import paths
from .stage import quiet


def _fresh(path) -> Sdf.Layer | None:
    """The layer as it is on disk now (not a copy the layer registry may hold), or None."""
    with quiet():
        try:
            return Sdf.Layer.OpenAsAnonymous(paths.library_path(path))
        except Tf.ErrorException:    # a damaged layer is one to redo, not an error of the batch
            return None
        except ValueError:           # a name that is not UTF-8: no fit wrote it (write.check_recordable)
            return None


def recorded(layer_path) -> dict | None:
    """The usdfog record of the fit layer at `layer_path` (customLayerData["usdfog"]), with its
    input hashes keyed by real path; None where there is no readable fit layer there."""
    if not os.path.isfile(layer_path):
        return None
    layer = _fresh(layer_path)
    data = dict(layer.customLayerData.get("usdfog", {})) if layer is not None else {}
    if not isinstance(data.get("sha256"), dict):
        return None
    base = pathlib.Path(os.path.realpath(layer_path)).parent
    # Paths are relative to the layer's directory where write.provenance could make them so.
    data["sha256"] = {os.path.realpath(base / p): digest for p, digest in data["sha256"].items()}
    return data


def lists_sublayer(shot_path, layer_path) -> bool:
    """Whether the shot's root layer lists `layer_path` among its sublayers (as `--into` puts it)."""
    shot = _fresh(shot_path) if os.path.isfile(shot_path) else None
    if shot is None:
        return False
    where, layer = os.path.dirname(os.path.realpath(shot_path)), os.path.realpath(layer_path)
    return any(os.path.realpath(os.path.join(where, p)) == layer for p in shot.subLayerPaths)
