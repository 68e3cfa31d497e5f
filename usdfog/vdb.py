"""OpenVDB density grids as plain arrays: the one module that reads and writes `.vdb` files.

The reader is OpenVDB's own Python module (`openvdb`, OpenVDB 12), which ships inside the bpy wheel
(Blender as a module, the optional `[blender]` extra, `bpy/<version>/python/lib/python3.*/site-packages`);
no `openvdb` or `pyopenvdb` is on PyPI, and Debian's `python3-openvdb` is built for numpy 1.x. It runs
in a child process, `python -m usdfog.vdb`, of the interpreter that runs bpy (`blender.python()`:
$USDFOG_BLENDER_PYTHON where set), never in usdfog's own: that module links Blender's bundled
OpenVDB, TBB and Imath and is built against bpy's numpy 1.26, which must not meet usd-core's
libraries and numpy 2 in one process (the reason `usdfog blender` runs bpy in a child too), and it
prints nanobind's leak report on stderr at exit. The child hands back plain data: the grid's
active voxels as a dense float32 array and its index-to-local transform.

Conventions: `values[i, j, k]` is the voxel at index (i, j, k) + `index_min` (OpenVDB's
copyToArray order: x first); voxel centres are at integer index coordinates, so the grid's voxels
fill the index box [index_min - 0.5, index_min + shape - 0.5]; `local_from_index` is the grid's
linear transform as a column-vector 4x4 (OpenVDB's world space is the Volume prim's local space).
Inactive voxels inside the box are the grid's background, outside it 0.

Errors: `GridError(kind, message)`, kind one of `KINDS`; usdfog/usd/read.py names the field prim and
attribute and raises InputError (missing, unreadable) or SceneError (the rest).
"""

from __future__ import annotations

import dataclasses
import glob
import importlib.util
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

MAX_SIDE = 1024                  # voxels along any axis of a grid's active box (a 3D texture's side)
MAX_VOXELS = 1 << 26             # voxels in all (256 MiB of float32 on the GPU)
KINDS = ("missing", "unreadable", "no-grid", "not-float", "empty", "too-large", "no-reader", "transform")
FLOAT_TYPES = ("float", "double", "half")     # OpenVDB value types read as a scalar density


class GridError(Exception):
    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@dataclasses.dataclass(frozen=True, eq=False)
class Grid:
    """A grid as the child read it (module docstring for the conventions)."""

    values: np.ndarray              # (nx, ny, nz) float32
    index_min: tuple[int, int, int]
    local_from_index: np.ndarray    # 4x4, column vectors
    value_type: str                 # OpenVDB's valueTypeName


def python() -> str:
    from . import blender     # the interpreter that runs bpy, and so has its openvdb
    return blender.python()


_CACHE: dict = {}     # (path, mtime, size, name, index) -> Grid: a command reads its stage several times
_CACHE_SIZE = 4


def read(path: str, name: str, index: int = 0) -> Grid:
    """The `index`-th grid called `name` in the .vdb file `path` (GridError otherwise). A file read
    before, unchanged since (its modification time and size), is not read again; its values are
    read-only."""
    if not os.path.exists(path):
        raise GridError("missing", "no such file")
    if not os.path.isfile(path):
        raise GridError("unreadable", "not a regular file")
    stat = os.stat(path)
    key = (os.path.realpath(path), stat.st_mtime_ns, stat.st_size, name, int(index))
    if key in _CACHE:
        return _CACHE[key]
    with tempfile.TemporaryDirectory(prefix="usdfog-vdb-") as folder:
        result = _run({"task": "read", "path": path, "name": name, "index": int(index), "out": folder})
        values = np.ascontiguousarray(np.load(os.path.join(folder, "values.npy")), dtype=np.float32)
    values.flags.writeable = False
    grid = Grid(values, tuple(result["index_min"]), np.asarray(result["local_from_index"], dtype=np.float64),
                result["value_type"])
    while len(_CACHE) >= _CACHE_SIZE:
        _CACHE.pop(next(iter(_CACHE)))
    _CACHE[key] = grid
    return grid


def write(path: str, grids: dict[str, tuple[np.ndarray, np.ndarray]], index_min=(0, 0, 0)) -> None:
    """Write grids {name: (values (nx, ny, nz), local_from_index 4x4)} to the .vdb `path` (for tests
    and benchmarks: grids of a known density): float grids, or vec3s grids for values (nx, ny, nz, 3).
    Every voxel of `values` is active."""
    with tempfile.TemporaryDirectory(prefix="usdfog-vdb-") as folder:
        entries = []
        for n, (values, matrix) in grids.items():
            file = os.path.join(folder, f"{len(entries)}.npy")
            np.save(file, np.ascontiguousarray(values, dtype=np.float32))
            entries.append({"name": n, "values": file, "local_from_index": np.asarray(matrix, float).tolist()})
        _run({"task": "write", "path": str(path), "grids": entries, "index_min": list(map(int, index_min))})


def _run(request: dict) -> dict:
    """Run `request` in `python -m usdfog.vdb`; the child's GridError is raised here again."""
    try:
        done = subprocess.run([python(), "-m", "usdfog.vdb"], input=json.dumps(request).encode(),
                              capture_output=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise GridError("no-reader", f"no OpenVDB reader: {python()} could not be run ({exc})") from None
    try:
        result = json.loads(done.stdout.decode(errors="replace").strip().splitlines()[-1])
    except (IndexError, ValueError):
        lines = [l for l in done.stderr.decode(errors="replace").splitlines() if l.strip()]
        raise GridError("no-reader", f"the OpenVDB reader ({python()}) stopped with exit status "
                                     f"{done.returncode}: {lines[-1].strip() if lines else 'no output'}") from None
    if "error" in result:
        raise GridError(result["kind"], result["error"])
    return result


# -- the child's side: OpenVDB's module -----------------------------------------------------------------

def _openvdb():
    """OpenVDB's module: importable as it is, or bpy's bundled copy (found without importing bpy)."""
    try:
        import openvdb
        return openvdb
    except ImportError:
        pass
    try:
        spec = importlib.util.find_spec("bpy")
    except (ImportError, ValueError):
        spec = None
    roots = list(spec.submodule_search_locations or []) if spec is not None else []
    for root in roots:
        for folder in sorted(glob.glob(os.path.join(root, "*", "python", "lib", "python3*", "site-packages"))):
            if glob.glob(os.path.join(folder, "openvdb*.so")):
                sys.path.append(folder)
                import openvdb
                return openvdb
    raise GridError("no-reader", f"no OpenVDB reader: {sys.executable} has neither openvdb nor bpy's copy of it "
                                 "(pip install 'usdfog[blender]', or name a Python that has it in "
                                 "$USDFOG_BLENDER_PYTHON)")


def _linear(vdb, transform) -> np.ndarray:
    """The grid's transform as a 4x4 (column vectors); GridError where it is not affine (a frustum)."""
    origin = np.array(transform.indexToWorld((0, 0, 0)), dtype=np.float64)
    m = np.eye(4)
    m[:3, 3] = origin
    for axis in range(3):
        e = [0, 0, 0]
        e[axis] = 1
        m[:3, axis] = np.array(transform.indexToWorld(tuple(e)), dtype=np.float64) - origin
    probe = np.array(transform.indexToWorld((7, -5, 3)), dtype=np.float64)
    if not transform.isLinear or not np.allclose(m[:3, :3] @ [7, -5, 3] + origin, probe, rtol=1e-9, atol=1e-9):
        raise GridError("transform", f"its transform ({transform.typeName()}) is not linear; usdfog reads linear "
                                     "(affine) grid transforms")
    if abs(np.linalg.det(m[:3, :3])) < 1e-300:
        raise GridError("transform", "its transform is singular")
    return m


def _read(vdb, request: dict) -> dict:
    path, name, index = request["path"], request["name"], request["index"]
    try:
        metadata = vdb.readAllGridMetadata(path)
    except Exception as exc:     # OpenVDB raises OSError/RuntimeError/ValueError for a file it cannot read
        raise GridError("unreadable", f"not an OpenVDB file OpenVDB reads ({' '.join(str(exc).split())})") from None
    names = [g.name for g in metadata]
    same = [i for i, n in enumerate(names) if n == name]
    if index < 0 or index >= len(same):
        have = ", ".join(f'"{n}"' for n in dict.fromkeys(names)) or "none"
        which = f'no grid named "{name}"' if not same else f'{len(same)} grid(s) named "{name}", no fieldIndex {index}'
        raise GridError("no-grid", f"{which} (its grids: {have})")
    grid = vdb.readAll(path)[0][same[index]] if len(same) > 1 or index else vdb.read(path, name)
    kind = grid.valueTypeName
    if kind not in FLOAT_TYPES:
        raise GridError("not-float", f'the grid "{name}" holds {kind} values, not a scalar float density')
    lo, hi = grid.evalActiveVoxelBoundingBox()
    shape = tuple(int(h) - int(l) + 1 for l, h in zip(lo, hi))
    if min(shape) < 1:
        raise GridError("empty", f'the grid "{name}" has no active voxels')
    if max(shape) > MAX_SIDE or int(np.prod(shape, dtype=np.int64)) > MAX_VOXELS:
        raise GridError("too-large", f'the grid "{name}" spans {"x".join(map(str, shape))} voxels; usdfog reads at most '
                                     f"{MAX_SIDE} a side and {MAX_VOXELS} in all")
    values = np.zeros(shape, dtype=np.float32)
    grid.copyToArray(values, ijk=tuple(int(v) for v in lo))
    np.save(os.path.join(request["out"], "values.npy"), values)
    return {"index_min": [int(v) for v in lo], "local_from_index": _linear(vdb, grid.transform).tolist(),
            "value_type": kind}


def _write(vdb, request: dict) -> dict:
    grids = []
    for entry in request["grids"]:
        values = np.load(entry["values"])
        grid = vdb.Vec3SGrid() if values.ndim == 4 else vdb.FloatGrid()      # (..., 3): a vector grid
        # a negative tolerance makes every voxel active, those equal to the background (0) too
        grid.copyFromArray(values, ijk=tuple(request["index_min"]),
                           tolerance=(-1.0,) * 3 if values.ndim == 4 else -1.0)
        grid.name = entry["name"]
        # OpenVDB's matrices are row-vector (translation in the last row): the transpose of ours
        grid.transform = vdb.createLinearTransform(np.asarray(entry["local_from_index"]).T.tolist())
        grid.gridClass = vdb.GridClass.FOG_VOLUME
        grids.append(grid)
    vdb.write(request["path"], grids=grids)
    return {}


def _main() -> int:
    request = json.loads(sys.stdin.buffer.read())
    try:
        vdb = _openvdb()
        result = (_read if request["task"] == "read" else _write)(vdb, request)
    except GridError as exc:
        result = {"error": str(exc), "kind": exc.kind}
    except Exception as exc:     # OpenVDB's own errors and bugs, as one line
        result = {"error": f"OpenVDB: {type(exc).__name__}: {' '.join(str(exc).split())}", "kind": "unreadable"}
    sys.stdout.write("\n" + json.dumps(result) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(_main())
