"""HDF5 primitives shared by run.h5 and the checkpoints: collective open (mpio, or rank 0
with a gather fallback), owned blocks written and read as hyperslabs in natural order, and the
output directory made collectively."""
from __future__ import annotations

import os

import h5py
import numpy as np

from ..core.errors import OutputError  # noqa: F401  (raised here; importable from here)




def make_directory(path: str, comm) -> None:
    """Create ``path`` on rank 0 and tell every rank whether it worked (collective: no rank is left
    waiting in a barrier when rank 0 fails)."""
    err = None
    if comm.Get_rank() == 0:
        try:
            os.makedirs(path, exist_ok=True)
            if not os.access(path, os.W_OK):
                err = f"output directory {path} is not writable"
        except OSError as exc:
            err = f"cannot create output directory {path}: {exc.strerror or exc}"
    err = comm.bcast(err, root=0)
    if err:
        raise OutputError(err)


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
