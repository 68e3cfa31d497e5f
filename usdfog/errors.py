"""One error hierarchy; only the CLI turns these into exit codes.

Every message is one line that names the file, prim or attribute at fault.
The exit codes are part of the CLI contract (README, "Exit codes").
"""


class UsdFogError(Exception):
    """Base class. `exit_code` is what `usdfog` exits with."""

    exit_code = 1


class UsageError(UsdFogError):
    """A malformed command line that only the inputs reveal (the same --layer twice)."""

    exit_code = 2


class FieldError(UsageError, ValueError):
    """A job field (a `usdfog fit` option, a manifest field) of the wrong type or value, or unknown.
    A ValueError too, as job_from_fields' callers have always caught."""

    def __init__(self, field: str, problem: str):
        super().__init__(f'field "{field}": {problem}')
        self.field, self.problem = field, problem

    def __reduce__(self):      # picklable with its two arguments (Dask sends errors between processes)
        return type(self), (self.field, self.problem)


class ManifestError(UsageError):
    """A batch manifest that cannot be run as written: refused whole, before any shot runs."""


class InputError(UsdFogError):
    """A stage or layer that cannot be opened: missing, unreadable, not USD."""

    exit_code = 3


class SceneError(UsdFogError):
    """The stage opened but its content is unusable: camera, lights, medium."""

    exit_code = 4


class OutputError(UsdFogError):
    """An output that cannot be written: unknown format, unwritable path."""

    exit_code = 5


class RenderError(UsdFogError):
    """The GL device failed, a renderer (Mitsuba, Blender) is missing, or a render produced non-finite values."""

    exit_code = 6


class NotConverged(UsdFogError):
    """A fit that did not converge, where the job required it (`--require-converged`)."""

    exit_code = 7


class ShotsFailed(UsdFogError):
    """A batch in which some shots failed; every other shot was fitted (`usdfog batch`)."""

    exit_code = 8


class ClusterError(UsdFogError):
    """The Dask cluster cannot be started or reached, or its workers cannot run usdfog's shots."""

    exit_code = 9
