"""Every process usdfog starts, and how each one ends.

usdfog starts two: the batch's LocalCluster (usdfog/batch/local.py: a Dask scheduler and its
nannies, their worker processes and multiprocessing's resource tracker) and the draw page's GL
process (usdfog/draw/worker.py). Each is a `Child`, a module of usdfog run as `python -m`, which

- leads a process group of its own, that every process it starts joins (Dask's workers and the
  resource tracker do), so that one signal ends them all. Ctrl-C at a terminal reaches usdfog
  alone, which then ends them;
- holds none of our standard streams: its stdin is a pipe from us (messages, and its lifeline), its
  stdout a pipe to us (messages), its stderr a pipe whose lines a thread here copies to our stderr.
  A caller that reads our output to its end (`subprocess.run(..., capture_output=True)`) sees the
  end when we exit, whatever became of our children. (A worker that outlived a batch by minutes,
  holding the batch's stdout and stderr, is why.);
- ends its group itself when we are gone, however we went (SIGKILL included): EOF on its stdin
  (`lifeline`) and, for a process that holds the interpreter for seconds at a time (a GL dispatch
  on llvmpipe), the kernel's parent-death signal (`adopted(death_signal=True)`);
- is ended by `Child.end`: SIGKILL to the whole group at once, then every process of the group
  reaped as the kernel finishes it, waiting END_TIMEOUT seconds at most, whatever the machine's
  load (a process still being torn down then is left to init; it holds nothing of our caller's).
  No orderly shutdown is waited for: nothing a child holds would be lost (a fit renames its layer
  into place only whole), and an orderly close is what waited on the load (Dask's nanny: "Worker
  process still alive after 4.0 seconds, killing").

While a Child lives, this process is a child subreaper (PR_SET_CHILD_SUBREAPER): a process of the
group whose parent died first (a worker, when SIGKILL ends its nanny's process before it) is
re-parented to us and reaped in `end`, not left to init.

Linux only, as usdfog is (EGL); prctl is called through libc.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection

END_TIMEOUT = 20.0          # seconds Child.end waits for the group to be reaped after SIGKILL (the kernel
                            # frees a worker of 650 MB in 4-8 s on this loaded 2-core machine)
PARENT_PID = "USDFOG_PARENT_PID"    # set for a Child: whom it belongs to (adopted checks it)

_PR_SET_PDEATHSIG = 1
_PR_SET_CHILD_SUBREAPER = 36
_PR_GET_CHILD_SUBREAPER = 37


def _prctl(option: int, value) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(option, value, 0, 0, 0) != 0:
        errno = ctypes.get_errno()
        raise OSError(errno, os.strerror(errno))


class _Subreaper:
    """PR_SET_CHILD_SUBREAPER while any Child lives, put back as it was after the last one."""

    def __init__(self):
        self._lock = threading.Lock()
        self._holders = 0
        self._before = 1

    def hold(self):
        with self._lock:
            if self._holders == 0:
                before = ctypes.c_int(0)
                _prctl(_PR_GET_CHILD_SUBREAPER, ctypes.byref(before))
                self._before = before.value
                if not self._before:
                    _prctl(_PR_SET_CHILD_SUBREAPER, 1)
            self._holders += 1

    def release(self):
        with self._lock:
            self._holders -= 1
            if self._holders == 0 and not self._before:
                _prctl(_PR_SET_CHILD_SUBREAPER, 0)


_SUBREAPER = _Subreaper()


class ChildGone(Exception):
    """The child ended (or closed its messages) before it answered."""


class Child:
    """`python -m module args...` as the module's docstring says: its own process group, messages
    on its stdin and stdout (`send`, `receive`), its stderr copied to ours line by line, and
    `end` to end it and every process it started. `name` is what messages call it."""

    def __init__(self, module: str, *args: str, name: str):
        self.name = name
        self._ended = False
        self._send_lock = threading.Lock()
        to_child, from_child = os.pipe(), os.pipe()      # (read, write) each; not inheritable
        _SUBREAPER.hold()
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", module, *args], stdin=to_child[0], stdout=from_child[1],
                stderr=subprocess.PIPE, process_group=0, env={**os.environ, PARENT_PID: str(os.getpid())})
        except BaseException:
            for fd in (*to_child, *from_child):
                os.close(fd)
            _SUBREAPER.release()
            raise
        os.close(to_child[0])
        os.close(from_child[1])
        self.pid = self._process.pid          # also its process group's id
        self._to = Connection(to_child[1], readable=False)
        self._from = Connection(from_child[0], writable=False)
        self._relay = threading.Thread(target=_relay, args=(self._process.stderr,), daemon=True,
                                       name=f"usdfog: {name}'s stderr")
        self._relay.start()

    def send(self, message) -> None:
        """A message (any picklable value) to the child; ChildGone where it has ended."""
        with self._send_lock:
            try:
                self._to.send(message)
            except (OSError, ValueError):     # its end closed (it died), or ours (ended)
                raise ChildGone(f"{self.name} ended ({self.exit_status()})") from None

    def receive(self, timeout: float | None = None):
        """The child's next message; TimeoutError after `timeout` seconds, ChildGone where it ended
        (or closed its messages) first."""
        try:
            ready = self._from.poll(timeout)
            message = self._from.recv() if ready else None
        except (EOFError, OSError, ValueError):   # its end closed (it died), or ours (ended)
            raise ChildGone(f"{self.name} ended ({self.exit_status()})") from None
        if not ready:
            raise TimeoutError(f"{self.name}: no answer in {timeout:g} s")
        return message

    def alive(self) -> bool:
        """Whether the child (its group's leader) is still running. It is not reaped here, so that
        its process group's id stays its own until `end`."""
        if self._ended:
            return False
        try:
            return os.waitid(os.P_PID, self.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is None
        except ChildProcessError:
            return False

    def exit_status(self) -> str:
        """How the child ended, in words ("still running" where it has not)."""
        code = self._process.returncode
        if code is None:
            try:
                result = os.waitid(os.P_PID, self.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
            except ChildProcessError:
                result = None
            if result is None:
                return "still running" if not self._ended else "ended"
            code = -result.si_status if result.si_code in (os.CLD_KILLED, os.CLD_DUMPED) else result.si_status
        return f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit code {code}"

    def end(self) -> None:
        """SIGKILL to the child's process group, then every process of it reaped: the child by
        us, the rest (re-parented to us, the subreaper) as well. Waits END_TIMEOUT seconds at
        most; idempotent."""
        if self._ended:
            return
        self._ended = True
        deadline = time.monotonic() + END_TIMEOUT
        try:
            # The leader is not reaped before this (alive() does not reap it), so the group's id
            # cannot have gone to another process.
            try:
                os.killpg(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            try:
                self._process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            _reap_group(self.pid, deadline)
        finally:
            for connection in (self._to, self._from):
                connection.close()
            # Every writer of its stderr is gone now: the relay reads to the end and stops.
            self._relay.join(max(0.0, deadline - time.monotonic()))
            _SUBREAPER.release()

    def __enter__(self) -> "Child":
        return self

    def __exit__(self, *exc):
        self.end()


def _relay(stream) -> None:
    """A child's stderr, line by line, to our stderr (whatever sys.stderr is when a line comes)."""
    with stream:
        for line in iter(stream.readline, b""):
            try:
                sys.stderr.write(line.decode("utf-8", "backslashreplace"))
                sys.stderr.flush()
            except (OSError, ValueError):     # our stderr closed: the line has nowhere to go
                pass


def _group(pgid: int) -> list[tuple[int, int]]:
    """(pid, parent pid) of every process in process group `pgid` (from /proc)."""
    members = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", "rb") as f:
                stat = f.read()
        except OSError:         # gone meanwhile
            continue
        fields = stat[stat.rindex(b")") + 2:].split()   # after "pid (comm) ": state, ppid, pgrp, ...
        if int(fields[2]) == pgid:
            members.append((int(entry.name), int(fields[1])))
    return members


def _reap_group(pgid: int, deadline: float) -> None:
    """Reap the (SIGKILLed) group's processes as they become ours, until none is left or the
    deadline passes."""
    me = os.getpid()
    while True:
        members = _group(pgid)
        for pid, parent in members:
            if parent == me:
                try:
                    os.waitpid(pid, os.WNOHANG)
                except ChildProcessError:
                    pass
        if not members or time.monotonic() >= deadline:
            return
        time.sleep(0.01)


# -- in the child ----------------------------------------------------------------------------------

def adopted(death_signal: bool = False) -> tuple[Connection, Connection]:
    """In a Child, first thing: its messages from the parent and to it. Standard input becomes
    /dev/null and standard output goes to standard error (the relayed one), so that neither the
    processes it starts nor a stray print touch the messages. `death_signal`: the kernel kills this
    process (SIGKILL) when the parent dies, for a child whose interpreter may be held for seconds
    (the lifeline thread could not run); a child that starts processes of its own wants `lifeline`
    instead, which ends them too."""
    parent = int(os.environ.pop(PARENT_PID, "0"))
    if death_signal:
        _prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if parent and os.getppid() != parent:    # the parent died before the death signal was asked for
        os._exit(1)
    receive, send = Connection(os.dup(0), writable=False), Connection(os.dup(1), readable=False)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    os.dup2(2, 1)
    return receive, send


def lifeline(receive: Connection, on_message=None) -> threading.Thread:
    """A thread that reads the parent's messages (`on_message(message)` for each) and, at their end
    (EOF: the parent closed them, or is gone), kills this process's whole group, this process
    included."""
    def watch():
        try:
            while True:
                message = receive.recv()
                if on_message is not None:
                    on_message(message)
        except (EOFError, OSError):
            pass
        finally:
            os.killpg(0, signal.SIGKILL)

    thread = threading.Thread(target=watch, daemon=True, name="usdfog: lifeline")
    thread.start()
    return thread
