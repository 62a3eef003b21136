"""HDF5 primitives shared by run.h5 and the checkpoints: collective open (mpio, or rank 0
with a gather fallback), owned blocks written and read as hyperslabs in natural order, the output
directory made collectively, and writes whose failure every rank agrees on (docs/running.md,
"When the disk fills").

A write that fails on one rank while the others go on leaves the ranks in different collectives
(HDF5's close is one): with the disk full on 2 ranks, one rank waited in HDF5's MPI_Barrier and the
other in its MPI_Bcast for ever.  So every batch of writes is checked first, collectively, against
the free space of its file system (:func:`check_room`), and runs inside :func:`agreed`, which
catches a failure on any rank and makes every rank raise the same :class:`WriteError` before any of
them starts another collective.
"""
from __future__ import annotations

import errno
import os
import re
import sys
from contextlib import contextmanager

import h5py
import numpy as np
from mpi4py import MPI

from ..core.errors import EXIT_WRITE, OutputError, WriteError, wait_or_abort  # noqa: F401  (OutputError: importable from here)

RESERVE = 1 << 18           #: bytes a write must leave free on its file system beyond its estimate
DATASET_OVERHEAD = 4096     #: bytes of HDF5 metadata counted per dataset a write creates
AGREE_WAIT = 60.0           #: seconds a rank waits for the others to agree on a write's outcome


def free_space(path: str) -> tuple[int, bool]:
    """(bytes free to an unprivileged writer, read-only) of the file system holding ``path``."""
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize, bool(st.f_flag & os.ST_RDONLY)


def _room(path: str) -> tuple[int, bool]:
    """:func:`free_space` of the file system that holds (or will hold) ``path``: measured at its
    nearest existing ancestor."""
    path = os.path.abspath(path)
    while not os.path.exists(path):
        path = os.path.dirname(path)
    return free_space(path)


def _free_or_zero(path: str) -> int:
    try:
        return _room(path)[0]
    except OSError:
        return 0


def check_room(path: str, nbytes: int, comm) -> None:
    """Collective: raise WriteError on every rank when the file system of ``path`` is read-only or
    has less than ``nbytes`` plus :data:`RESERVE` free (rank 0 measures, everyone hears)."""
    verdict = None
    if comm.Get_rank() == 0:
        try:
            free, readonly = _room(path)
            if readonly:
                verdict = (errno.EROFS, free, "")
            elif free < nbytes + RESERVE:
                verdict = (errno.ENOSPC, free, f"the write needs about {(nbytes + RESERVE) / 2**20:.1f} MiB "
                                               f"with its reserve")
        except OSError as exc:
            verdict = (exc.errno or errno.EIO, 0, "")
    verdict = comm.bcast(verdict, root=0)
    if verdict is not None:
        raise WriteError(path, *verdict)


def blocks_bytes(blocks: dict) -> int:
    """Bytes a :func:`write_blocks` of ``blocks`` adds to a file, metadata included (an estimate)."""
    total = 0
    for shape, ranges, data in blocks.values():
        total += int(np.prod(tuple(shape) + data.shape[len(ranges):])) * data.dtype.itemsize + DATASET_OVERHEAD
    return total


_BROKEN = []       # files whose close failed: never released (see close_h5)


def close_h5(h5) -> None:
    """Close ``h5`` (None: nothing).  A file whose close fails (no space for HDF5's metadata) is kept
    referenced for the rest of the process: releasing it would make HDF5 flush it again, which ended
    in a segmentation fault (H5F__close_cb); the process then ends without HDF5's exit handlers
    (cli.py), its data already lost."""
    if h5 is None:
        return
    try:
        h5.close()
    except BaseException:
        _BROKEN.append(h5)
        raise


def _errno_of(exc: BaseException) -> int:
    """The system error number of a failed write: OSError's own, or the one HDF5 names in its message."""
    if isinstance(exc, OSError) and exc.errno:
        return exc.errno
    found = re.search(r"errno = (\d+)", str(exc))
    return int(found.group(1)) if found else errno.EIO


@contextmanager
def agreed(path: str, comm, wait: float = AGREE_WAIT):
    """Run a batch of writes of ``path`` on every rank of ``comm``; if it fails on any rank (an
    OSError or HDF5's RuntimeError), every rank raises the same WriteError.

    The outcome is agreed in a non-blocking reduction on ``comm`` (not HDF5's own duplicate of it,
    so no message of HDF5's can match it).  A rank still inside the write after ``wait`` seconds is
    stuck in one of HDF5's collectives that a failed rank left: the ranks that arrived then say so
    on one line and abort the job (exit code 5), and the newest checkpoint stays on disk."""
    failure = 0
    # A failed HDF5 close leaves h5py objects whose release fails too; h5py reports those through
    # sys.unraisablehook ("Exception ignored in ... file write failed"), a traceback per object.
    # During the write they are collected here instead, and count as the write's failure.
    # Cython prints their tracebacks on the process's stderr itself: that goes to a memory file for
    # the write's duration, and back to stderr only if the write succeeded.
    ignored = []
    previous_hook = sys.unraisablehook
    sys.unraisablehook = ignored.append
    sys.stderr.flush()
    captured, saved = os.memfd_create("hmpnm-write-stderr"), os.dup(2)
    os.dup2(captured, 2)
    try:
        yield
    except (OSError, RuntimeError) as exc:
        if isinstance(exc, WriteError):
            raise
        failure = _errno_of(exc)
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        sys.unraisablehook = previous_hook
        if not failure and not ignored:
            os.lseek(captured, 0, os.SEEK_SET)
            text = os.read(captured, 1 << 20)
            if text:
                os.write(2, text)
        os.close(captured)
    if not failure and ignored:
        failure = _errno_of(ignored[0].exc_value)
    mine = np.array([failure], dtype=np.int64)
    worst = np.zeros(1, dtype=np.int64)
    wait_or_abort(comm.Iallreduce(mine, worst, op=MPI.MAX), comm, wait, EXIT_WRITE,
                  f"cannot write {path}: {errno.errorcode.get(failure, failure)} on rank {comm.Get_rank()}, and the "
                  f"other ranks did not finish the write within {wait:.0f} s; the job is aborted; the newest "
                  f"checkpoint is kept")
    if worst[0]:
        raise WriteError(path, int(worst[0]), comm.bcast(_free_or_zero(path) if comm.Get_rank() == 0 else 0, root=0))


def make_directory(path: str, comm, running: bool = False) -> None:
    """Create ``path`` on rank 0 and tell every rank whether it worked (collective: no rank is left
    waiting in a barrier when rank 0 fails).  Before a run that is bad input (OutputError); with
    ``running`` (a checkpoint directory mid-run) a WriteError."""
    err = None
    if comm.Get_rank() == 0:
        try:
            os.makedirs(path, exist_ok=True)
            if not os.access(path, os.W_OK):
                readonly = _room(path)[1]
                err = (f"output directory {path} is not writable", errno.EROFS if readonly else errno.EACCES)
        except OSError as exc:
            err = (f"cannot create output directory {path}: {exc.strerror or exc}", exc.errno or errno.EIO)
    err = comm.bcast(err, root=0)
    if err:
        if running:
            raise WriteError(path, err[1], comm.bcast(_free_or_zero(path) if comm.Get_rank() == 0 else 0, root=0))
        raise OutputError(err[0])



def open_h5(path: str, mode: str, comm, reuse_freed_space: bool = False):
    """Open an HDF5 file for collective use: mpio driver when several ranks run and h5py has MPI,
    else on rank 0 only (other ranks get None).  Returns (handle, gather) where gather says that
    blocks must be sent to rank 0.

    HDF5's own file locking is off: a reader (``hmpnm info``, ParaView) that holds run.h5 open
    would otherwise make the job's next write fail, and MPI-IO takes no HDF5 lock anyway.  Two
    writers are kept apart by the run directory's lock (rundir.py).

    ``reuse_freed_space`` (for a file created with mode "w" that later drops data: run.h5) keeps
    HDF5's free-space records in the file, so that space freed in one open (the "final" fields of
    a stopped run, deleted when it is restarted) is reused by a later open; such a file needs
    HDF5 >= 1.10.  The records are written at close, so a writer must not flush() such a file and
    keep it open (docs/file-format.md, "Free-space records", has what was measured)."""
    size, rank = comm.Get_size(), comm.Get_rank()
    parallel = size > 1 and h5py.get_config().mpi
    create = dict(fs_strategy="fsm", fs_persist=True) if reuse_freed_space and mode == "w" else {}
    if parallel:
        return h5py.File(path, mode, driver="mpio", comm=comm, locking=False, **create), False
    return (h5py.File(path, mode, locking=False, **create) if rank == 0 else None), size > 1


def _hyperslab(ranges) -> tuple:
    return tuple(slice(s, e) for s, e in ranges)


def write_blocks(h5, comm, gather: bool, prefix: str, blocks: dict) -> None:
    """Write owned blocks ``name -> (global shape, index ranges, array)`` as datasets
    ``prefix/name`` (collective).  In mpio mode each rank writes its own hyperslab."""
    rank = comm.Get_rank()
    for name, (shape, ranges, data) in blocks.items():
        path = f"{prefix}/{name}"
        extra = data.shape[len(ranges):]
        if gather:
            parts = comm.gather((ranges, data), root=0)
            if rank == 0:
                full = np.zeros(tuple(shape) + extra, dtype=data.dtype)
                for rg, d in parts:
                    full[_hyperslab(rg)] = d
                if path in h5:
                    del h5[path]
                h5.create_dataset(path, data=full)
            continue
        if path in h5:           # collective on every rank in mpio mode
            del h5[path]
        ds = h5.create_dataset(path, shape=tuple(shape) + extra, dtype=data.dtype)
        if all(e > s for s, e in ranges):
            ds[_hyperslab(ranges)] = data


def read_blocks(path: str, prefix: str, blocks: dict) -> dict:
    """Read owned blocks ``name -> index ranges`` of ``prefix/name`` (every rank reads its own
    hyperslab with plain h5py; no collective call)."""
    out = {}
    with h5py.File(path, "r") as h5:
        for name, ranges in blocks.items():
            out[name] = h5[f"{prefix}/{name}"][_hyperslab(ranges)]
    return out
