"""An advisory lock per run directory, so that two processes never train into one.

:func:`lock_run_dir` takes an exclusive ``flock`` on ``<run_dir>/.lock`` and holds it until the process ends (or
:func:`unlock_run_dir`). A second process asking for the same directory is refused at once with
:class:`RunDirBusyError`, naming the holder (pid, host, start time, written into the lock file). The kernel drops
an ``flock`` when its process dies, so a run killed with SIGKILL leaves no stale lock: the file stays, the lock
does not. Within one process the lock is re-entrant (a pipeline that reruns a stage in-process is not refused by
itself).

Examples:
    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> lock_run_dir(d)
    >>> lock_run_dir(d)  # re-entrant in the same process
    >>> unlock_run_dir(d)
"""
from __future__ import annotations

import fcntl
import os
import socket
import time
from pathlib import Path

__all__ = ["RunDirBusyError", "lock_run_dir", "unlock_run_dir", "LOCK_NAME"]

LOCK_NAME = ".lock"
_HELD: dict[str, object] = {}


class RunDirBusyError(ValueError):
    """Another live process holds the run directory's lock."""


def _key(run_dir) -> tuple:
    """The directory's identity (device, inode), so that a directory renamed while this process holds it is still
    recognised as held (a second ``flock`` of the same file from this process would block against the first)."""
    st = os.stat(run_dir)
    return st.st_dev, st.st_ino


def lock_run_dir(run_dir: str | os.PathLike, *, wait: bool = False, what: str = "run directory") -> None:
    """Hold ``run_dir``'s lock for the rest of this process (creating the directory).

    Keyword Args:
        wait: block until the other process lets go, instead of refusing (for shared caches such as a study's
            ``data.root``: runs queue up instead of crashing).
        what: how the directory is named in the refusal.

    Raises:
        RunDirBusyError: another process holds it (and ``wait`` is False).
    """
    path = Path(run_dir)
    path.mkdir(parents=True, exist_ok=True)
    key = _key(path)
    if key in _HELD:
        return
    f = open(path / LOCK_NAME, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise RunDirBusyError(f"{run_dir}: this {what} is in use by {holder}; wait for it to finish, or give this run "
                              "another directory") from None
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    f.flush()
    _HELD[key] = f


def unlock_run_dir(run_dir: str | os.PathLike) -> None:
    """Let go of ``run_dir``'s lock (a no-op when this process does not hold it)."""
    try:
        key = _key(run_dir)
    except FileNotFoundError:
        return
    f = _HELD.pop(key, None)
    if f is not None:
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()
