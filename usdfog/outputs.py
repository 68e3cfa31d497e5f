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
import os
import pathlib
import re
import tempfile

import filelock

from .errors import OutputError
from .paths import library_path, utf8_name

_OWNER = re.compile(r"\.usdfog-(\d+)-")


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


def clean_stale(path: pathlib.Path):
    """Remove temporary siblings of `path` left by processes that no longer run."""
    prefix, suffix = _prefix(path), utf8_name(path.suffix)
    with contextlib.suppress(OSError):
        for entry in os.scandir(path.parent if str(path.parent) else "."):
            if entry.name.startswith(prefix) and entry.name.endswith(suffix):
                owner = _OWNER.match(entry.name[len(prefix) - len(".usdfog-"):])
                if owner and not _alive(int(owner.group(1))):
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


def edit_lock(path) -> filelock.FileLock:
    """The lock every usdfog writer of this file (an `--into` shot, a pattern layer, a batch's
    results) takes while it re-reads, edits and replaces or appends to it: a hidden sibling,
    `.<name>.usdfog-lock` (it stays; holding it is what counts)."""
    path = pathlib.Path(os.path.realpath(path))
    return filelock.FileLock(str(path.with_name(f".{path.name}.usdfog-lock")))
