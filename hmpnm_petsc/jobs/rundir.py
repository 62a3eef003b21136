"""The run directory: who may write it, what it holds, and what is never destroyed silently.

A run directory holds ``run.h5``, ``run.xdmf``, ``checkpoints/`` and, while a job writes it,
``hmpnm.lock``.  Rank 0 of the job holds an exclusive POSIX record lock (``fcntl.lockf``) on the
lock file for the whole run and writes its host, process id and start time into it.  The kernel
(or the NFS/Lustre lock manager) drops the lock when the process dies, however it dies, so a
second job on the same directory is refused while the first one lives, and the restart of a job
that was killed takes the lock over.  MPI-IO takes no HDF5 file lock, so this lock, not HDF5's, is
what keeps two jobs from writing one ``run.h5``.

Nothing a user made is deleted unless asked: a directory that holds a run is refused as the
output of a new run unless ``--overwrite`` is given; a ``run.h5`` that cannot be reopened is moved
aside, not replaced; checkpoints that a restart from an older one abandons are moved into
``checkpoints/abandoned/``.
"""
from __future__ import annotations

import errno
import glob
import os
import socket
import time

from ..core.errors import InputError

LOCK_NAME = "hmpnm.lock"
RUN_FILES = ("run.h5", "run.xdmf")


class RunDirectoryError(InputError):
    """The output directory cannot be used as asked (exit code 2)."""


def run_contents(directory: str) -> list[str]:
    """The names of the run files in ``directory`` (run.h5, run.xdmf, checkpoints), [] if none."""
    found = [name for name in RUN_FILES if os.path.exists(os.path.join(directory, name))]
    if glob.glob(os.path.join(directory, "checkpoints", "ckpt_*.h5")):
        found.append("checkpoints/")
    return found


def clear_run(directory: str) -> None:
    """``--overwrite``: remove what ``hmpnm run`` wrote there (run files and checkpoints, nothing
    else: figures or the user's own files stay)."""
    for name in RUN_FILES + ("run.xdmf.tmp",):
        path = os.path.join(directory, name)
        if os.path.exists(path):
            os.remove(path)
    for path in glob.glob(os.path.join(directory, "checkpoints", "ckpt_*")):
        os.remove(path)


def move_aside(path: str, tag: str) -> str:
    """Rename ``path`` to ``path.<tag>`` (``path.<tag>.2``, ... if taken); return the new name."""
    target = f"{path}.{tag}"
    k = 1
    while os.path.exists(target):
        k += 1
        target = f"{path}.{tag}.{k}"
    os.replace(path, target)
    return target


class RunLock:
    """Exclusive lock of one run directory, held by rank 0 from start to exit."""

    def __init__(self, directory: str):
        self.directory = directory
        self.path = os.path.join(directory, LOCK_NAME)
        self.fd = None
        self.previous = ""          #: the holder named in a stale lock file that was taken over

    @staticmethod
    def _describe(text: str) -> str:
        info = dict(item.split("=", 1) for item in text.split() if "=" in item)
        if not info:
            return "another job"
        return (f"host {info.get('host', '?')}, process {info.get('pid', '?')}, "
                f"since {info.get('since', '?').replace('T', ' ')}")

    def acquire(self) -> "RunLock":
        """Take the lock or raise RunDirectoryError naming the job that holds it."""
        import fcntl
        os.makedirs(self.directory, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                failure = exc
                break
            # A job that ended between our open and our lock removed the file: the lock we hold is
            # then on an unlinked inode, and a third job could lock a new file of that name.
            mine = os.fstat(fd)
            try:
                named = os.stat(self.path)
            except FileNotFoundError:
                named = None
            if named is not None and (mine.st_ino, mine.st_dev) == (named.st_ino, named.st_dev):
                failure = None
                break
            os.close(fd)
        if failure is not None:
            exc = failure
            holder = self._describe(os.pread(fd, 4096, 0).decode(errors="replace"))
            os.close(fd)
            if exc.errno in (errno.EACCES, errno.EAGAIN):
                raise RunDirectoryError(
                    f"output directory {self.directory} is in use by a running hmpnm job ({holder}); "
                    f"wait for it to end or stop it (kill -TERM), then use --restart") from None
            raise RunDirectoryError(
                f"cannot lock {self.path} ({exc.strerror}); this file system has no working locks: if "
                f"no job is writing {self.directory} ({holder}), remove {self.path} and try again") from None
        old = os.pread(fd, 4096, 0).decode(errors="replace").strip()
        if old:
            self.previous = self._describe(old)
        stamp = (f"host={socket.gethostname()} pid={os.getpid()} "
                 f"since={time.strftime('%Y-%m-%dT%H:%M:%S')}\n").encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, stamp, 0)
        os.fsync(fd)
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.remove(self.path)        # still holding the lock: no other job can be between
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None
