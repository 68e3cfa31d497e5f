"""`usdfog batch`: many shots fitted on Dask distributed (manifest.py: the shots; engine.py: the
cluster and the stream of results; worker.py: what runs on a worker; resume.py: what --resume skips;
results.py: the results file and the tally)."""

from .engine import ALLOWED_FAILURES, LOST_SHOT, BatchOptions, connect, run_batch, stream
from .manifest import Shot, read_manifest
from .results import Tally, shot_line

__all__ = ["ALLOWED_FAILURES", "LOST_SHOT", "BatchOptions", "Shot", "Tally", "connect", "read_manifest",
           "run_batch", "shot_line", "stream"]
