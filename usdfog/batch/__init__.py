"""`usdfog batch`: many shots fitted on Dask distributed (manifest.py: the shots; engine.py: the
cluster and the stream of results; local.py: the LocalCluster's own process; worker.py: what runs
on a worker; resume.py: what --resume skips; results.py: the results file and the tally).

The names below load on first use: `python -m usdfog.batch.local` (the LocalCluster's process, and
the module its workers start from) imports this package without the fit behind engine.py.
"""

import importlib

_NAMES = {"ALLOWED_FAILURES": "local", "LOST_SHOT": "engine", "BatchOptions": "engine", "connect": "engine",
          "run_batch": "engine", "stream": "engine", "Shot": "manifest", "read_manifest": "manifest",
          "Tally": "results"}

__all__ = sorted(_NAMES)


def __getattr__(name: str):
    if name not in _NAMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
