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
    """The GL device failed, or a render produced non-finite values."""

    exit_code = 6


class NotConverged(UsdFogError):
    """A fit that did not converge, where the job required it (`--require-converged`)."""

    exit_code = 7


EXIT_CODES = {
    0: "success",
    1: "unexpected internal error (a bug: please report it)",
    2: "usage error: unknown option, malformed value",
    InputError.exit_code: "input file missing, unreadable or not a USD file",
    SceneError.exit_code: "stage content unusable: camera, lights or fog medium",
    OutputError.exit_code: "output cannot be written",
    RenderError.exit_code: "GL device or path tracer unavailable, or render not finite",
    NotConverged.exit_code: "the fit did not converge and --require-converged was given (nothing written)",
}
