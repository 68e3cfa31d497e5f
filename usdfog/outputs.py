"""Writing files whole or not at all.

Every file usdfog writes goes first to a temporary sibling, `.<stem>.usdfog-<pid>-<random><suffix>`
(the suffix kept, so that USD and OpenImageIO pick the format), and is renamed over the target only
when complete. The sibling's name is UTF-8 whatever the target's (a byte of the stem that is not
UTF-8 becomes U+FFFD) and its path one that USD and OpenImageIO can be handed (paths.py): the
rename gives the file its name. A job with several outputs stages them all in one `Outputs` and
renames them together at the end, so a failure, Ctrl-C or SIGTERM anywhere before leaves none of
them. SIGKILL can leave a temporary sibling behind: the next write of the same file removes those
whose process is gone.
"""

from __future__ import annotations

import contextlib
import errno
import os
import pathlib
import re
import shutil
import stat
import tempfile

import filelock

from .errors import OutputError
from .paths import library_path, utf8_name


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _prefix(path: pathlib.Path) -> str:
    return f".{utf8_name(path.stem)}.usdfog-"


def _stale_names(path: pathlib.Path) -> re.Pattern:
    """The names of `path`'s temporary siblings: ours, `.<stem>.usdfog-<pid>-<random><suffix>`,
    and USD's own of those, which its writer makes beside the file it writes and renames over it
    (TfSafeOutputFile: the name without its suffix, a dot and 6 random characters): `.<stem>.usdfog-
    <pid>-<random>.<random>`. Group 1 is the pid."""
    stem, suffix = re.escape(_prefix(path)), re.escape(utf8_name(path.suffix))
    return re.compile(rf"{stem}(\d+)-[A-Za-z0-9_]+(?:{suffix}|\.[A-Za-z0-9_]+)")


def clean_stale(path: pathlib.Path):
    """Remove temporary siblings of `path` (ours and USD's: _stale_names) left by processes that
    no longer run."""
    names = _stale_names(path)
    with contextlib.suppress(OSError):
        for entry in os.scandir(path.parent if str(path.parent) else "."):
            owner = names.fullmatch(entry.name)
            if owner and not _alive(int(owner.group(1))) and entry.is_file(follow_symlinks=False):
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)


def temporary_sibling(path: pathlib.Path) -> pathlib.Path:
    """A new, empty temporary sibling of `path`, as USD and OpenImageIO can be handed it."""
    clean_stale(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent if str(path.parent) else ".",
                                   prefix=f"{_prefix(path)}{os.getpid()}-", suffix=utf8_name(path.suffix))
        os.close(fd)
    except OSError as exc:
        raise OutputError(f"{path}: not writable ({exc.strerror})") from None
    return pathlib.Path(library_path(tmp))


def _replace(tmp: pathlib.Path, path: pathlib.Path):
    try:
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror})") from None


def check_writable(path: pathlib.Path):
    """Fail when `path` cannot be replaced: an existing file without write permission (its mode, not
    only os.access, which says yes to root), or a directory where no sibling can be created."""
    path = pathlib.Path(path)
    if path.exists() and (not os.access(path, os.W_OK) or not path.stat().st_mode & 0o222):
        raise OutputError(f"{path}: is read-only")
    with atomic_path(path, replace=False):
        pass


@contextlib.contextmanager
def atomic_path(path: pathlib.Path, replace: bool = True):
    """A temporary sibling of `path` that replaces `path` when the block succeeds (and `replace`)."""
    path = pathlib.Path(path)
    tmp = temporary_sibling(path)
    try:
        yield str(tmp)
        if replace:
            _replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


class Outputs:
    """A job's outputs, staged in temporary siblings and renamed into place together by `commit`;
    leaving the block without committing (an error, an interrupt) removes every staged file."""

    def __init__(self):
        self._staged: list[tuple[pathlib.Path, pathlib.Path]] = []
        self._made: list[pathlib.Path] = []      # directories made for the outputs, removed unless committed

    def directory(self, path: pathlib.Path):
        """Make the directory `path` (and its missing parents) for outputs to be staged in."""
        path = pathlib.Path(path)
        missing = [p for p in (path, *path.parents) if not p.exists()]
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{path}: cannot make the directory ({exc.strerror})") from None
        self._made += missing

    def stage(self, path: pathlib.Path) -> pathlib.Path:
        """Where to write `path`'s content for now."""
        tmp = temporary_sibling(pathlib.Path(path))
        self._staged.append((tmp, pathlib.Path(path)))
        return tmp

    def commit(self):
        for tmp, path in self._staged:
            _replace(tmp, path)
        self._staged.clear()
        self._made.clear()

    def __enter__(self) -> "Outputs":
        return self

    def __exit__(self, *exc):
        for tmp, _ in self._staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        for made in self._made:      # deepest first
            with contextlib.suppress(OSError):
                made.rmdir()
        self._staged.clear()
        self._made.clear()


class EditLock:
    """A file's edit lock (edit_lock): filelock's, with a lock file that cannot be used (a directory
    or a symlink in its place, a folder that cannot be written) an OutputError naming it, and
    filelock.Timeout as it is. A `with` block waits for it; `acquire(timeout=0)` refuses at once."""

    def __init__(self, path: pathlib.Path):
        self.path = path
        self._lock = filelock.FileLock(str(path))

    def acquire(self, timeout: float = -1):
        try:
            self._lock.acquire(timeout=timeout)
        except filelock.Timeout:
            raise
        except OSError as exc:
            raise self._unusable(exc.errno, exc.strerror) from None

    def _unusable(self, code: int, strerror: str = "") -> OutputError:
        why = {errno.ELOOP: "a symbolic link is in its place", errno.EISDIR: "a directory is in its place"}.get(
            code, strerror)
        return OutputError(f"{self.path}: cannot take the lock ({why}); remove it")

    def release(self):
        self._lock.release()

    def check(self):
        """Fail now, creating nothing, where `acquire` would fail after the work: a directory or a
        symbolic link in the lock file's place."""
        with contextlib.suppress(FileNotFoundError):
            mode = os.lstat(self.path).st_mode
            if stat.S_ISLNK(mode) or stat.S_ISDIR(mode):
                raise self._unusable(errno.ELOOP if stat.S_ISLNK(mode) else errno.EISDIR)

    def __enter__(self) -> "EditLock":
        self.acquire()
        return self

    def __exit__(self, *exc):
        self.release()


def private_directory(prefix: str) -> tempfile.TemporaryDirectory:
    """A directory of this process's own in the system's temporary folder, `<prefix><pid>-<random>`
    (mode 0700), removed when it is cleaned up; the ones of this prefix that processes of ours
    which no longer run left behind (a SIGKILL) are removed first, as clean_stale does for files."""
    pattern = re.compile(rf"{re.escape(prefix)}(\d+)-[A-Za-z0-9_]+")
    folder = tempfile.gettempdir()
    with contextlib.suppress(OSError):
        for entry in os.scandir(folder):
            owner = pattern.fullmatch(entry.name)
            if (owner and not _alive(int(owner.group(1))) and entry.is_dir(follow_symlinks=False)
                    and entry.stat(follow_symlinks=False).st_uid == os.getuid()):
                shutil.rmtree(entry.path, ignore_errors=True)
    return tempfile.TemporaryDirectory(prefix=f"{prefix}{os.getpid()}-", ignore_cleanup_errors=True)


def edit_lock(path) -> EditLock:
    """The lock every usdfog writer of this file (an `--into` shot, a pattern layer, a batch's
    results) takes while it re-reads, edits and replaces or appends to it: a hidden sibling,
    `.<name>.usdfog-lock` (it stays; holding it is what counts)."""
    path = pathlib.Path(os.path.realpath(path))
    return EditLock(path.with_name(f".{path.name}.usdfog-lock"))
