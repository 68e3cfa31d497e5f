"""`--resume`: whether a shot's fit layer is already there and made from the inputs as they are now.

A layer's provenance (usd/write.py) records the sha256 of every input the fit read: every file the
stage composed, the target, what the `--into` shot composes. The shot is done when the layer exists,
every recorded input still has its recorded hash, the job's own inputs (stage, layers, target) are
among those recorded, and an `--into` shot still lists the layer. Options are not compared: a rerun
with other options is a rerun without --resume.
"""

from __future__ import annotations

import hashlib
import os

from ..job import FitJob, default_output
from ..usd import provenance


def _sha256(path) -> str | None:
    """The file's sha256 as the provenance records it; None where it cannot be read now."""
    if not os.path.isfile(path):          # gone, or no longer a regular file (a FIFO would block)
        return None
    try:
        with open(path, "rb") as f:
            return hashlib.file_digest(f, "sha256").hexdigest()
    except OSError:
        return None


def output_of(job: FitJob):
    return job.out if job.out is not None else default_output(job.stage)


def done_before(job: FitJob) -> dict | None:
    """The fit record of the shot's layer when the shot needs no refit, else None."""
    out = output_of(job)
    record = provenance.recorded(out)
    if record is None:
        return None
    hashes = record["sha256"]
    named = [job.stage, *job.layers, *([job.target] if job.target is not None else [])]
    if any(os.path.realpath(p) not in hashes for p in named):
        return None                       # the job now names an input that layer was not made from
    if any(_sha256(path) != digest for path, digest in hashes.items()):
        return None                       # an input changed, or is gone (the fit will say so)
    if job.into is not None and not provenance.lists_sublayer(job.into, out):
        return None                       # killed between writing the layer and editing the shot
    return record
