"""One error hierarchy; only the CLI turns these into exit codes.

Every message is one line that names the file, prim or attribute at fault.
The exit codes are part of the CLI contract (README, "Exit codes").
"""


class UsdFogError(Exception):
    """Base class. `exit_code` is what `usdfog` exits with; a subclass gives its own on its class
    line (`class SceneError(UsdFogError, exit_code=4)`), so the codes read as one table."""

    exit_code = 1

    def __init_subclass__(cls, exit_code: int | None = None, **kwargs):
        super().__init_subclass__(**kwargs)
        if exit_code is not None:
            cls.exit_code = exit_code


class UsageError(UsdFogError, exit_code=2):
    """A malformed command line that only the inputs reveal (the same --layer twice)."""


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


class InputError(UsdFogError, exit_code=3):
    """A stage or layer that cannot be opened: missing, unreadable, not USD."""


class SceneError(UsdFogError, exit_code=4):
    """The stage opened but its content is unusable: camera, lights, medium."""


class OutputError(UsdFogError, exit_code=5):
    """An output that cannot be written: unknown format, unwritable path."""


class RenderError(UsdFogError, exit_code=6):
    """The GL device failed, a renderer (Mitsuba, Blender) is missing, or a render produced non-finite values."""


class NotConverged(UsdFogError, exit_code=7):
    """A fit that did not converge, where the job required it (`--require-converged`)."""


class ShotsFailed(UsdFogError, exit_code=8):
    """A batch in which some shots failed; every other shot was fitted (`usdfog batch`)."""


class ClusterError(UsdFogError, exit_code=9):
    """The Dask cluster cannot be started or reached, or its workers cannot run usdfog's shots."""
