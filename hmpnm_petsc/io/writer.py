"""The writer of ``DIR/run.h5``: time series and field snapshots in natural (global) order.

Layout (docs/file-format.md): file attributes ``format_version, config, percolated, n_ranks``;
``/series/<name>`` one row per completed step; ``/fields/<group>/<name>`` arrays indexed ``[j, i]``
(``[k, j, i]`` on the cubic lattice); in 2D ``/xdmf/...`` the flat views that run.xdmf names.
Under mpirun with an MPI-enabled h5py every rank writes its own block of each field (driver
``mpio``); no rank holds a global field.  On one process the file is written serially.  When h5py
lacks MPI but several ranks run, blocks are gathered to rank 0 (a fallback, announced once).
"""
from __future__ import annotations

import os
from contextlib import contextmanager

import numpy as np
from petsc4py import PETSc

from ..core.config import FORMAT_VERSION
from .fields import aperture_blocks, field_blocks, mesh_blocks
from .h5 import (DATASET_OVERHEAD, agreed, blocks_bytes, check_room, close_h5, make_directory, open_h5,
                 write_blocks)
from .series import INT_SERIES, SERIES
from .text_file import replace_text
from .xdmf import MESH_FIELDS, SNAPSHOT_FIELDS, drop_views, write_views, xdmf_text

_EV_OUTPUT = PETSc.Log.Event("hmpnm.output")


class Writer:
    """Owns ``DIR/run.h5`` for the duration of a run (all methods are collective).

    The file is opened for each batch of writes (series rows, a snapshot) and closed right after,
    so that between batches it is complete and consistent on disk: a job killed at a random moment
    (SIGKILL, a node failure) leaves a readable run.h5 unless the kill falls inside a write, and
    ``hmpnm info`` or ParaView can read it while the job runs.

    Every batch is first checked against the free space (h5.check_room) and runs inside h5.agreed,
    so that a full disk, a quota or a read-only file system raises the same WriteError on every
    rank, before or right after the batch, never a hang in a collective."""

    SERIES_BATCH = 256          #: series rows buffered between writes

    def __init__(self, directory: str, sim_cfg, lat, resume_step: int | None = None):
        """Create ``directory/run.h5``, or with ``resume_step`` reopen it to continue a restarted run:
        series rows and snapshots after that step (written before the job stopped) are dropped."""
        self.lat, self.comm = lat, lat.mpi
        self.rank, self.size = self.comm.Get_rank(), self.comm.Get_size()
        self.directory = directory
        make_directory(directory, self.comm)
        self.path = os.path.join(directory, "run.h5")
        exists = self.comm.bcast(os.path.isfile(self.path) if self.rank == 0 else None, root=0)
        self.created = resume_step is None or not exists
        self._pending: list[dict] = []
        self._written = 0
        self._snaps: list[tuple[str, float, int]] = []     # (group, time, float bytes) of the step_<k> snapshots
        # Snapshot fields in float32 halve the output (output.precision); checkpoints stay float64.
        self.float_type = np.float32 if sim_cfg.output.precision == "single" else np.float64
        self.gather = False
        setup = blocks_bytes(mesh_blocks(lat)) + (len(SERIES) + 2) * DATASET_OVERHEAD if self.created else 0
        with self._file("w" if self.created else "a", setup) as h5:
            if self.gather and self.rank == 0:
                print("note: h5py without MPI; fields are gathered to rank 0 for output", flush=True)
            if self.created:
                self._attrs(h5, format_version=np.int64(FORMAT_VERSION), config=sim_cfg.to_toml(),
                            percolated=False, n_ranks=np.int64(self.size))
                for name in SERIES:
                    dtype = np.int64 if name in INT_SERIES else np.float64
                    if h5 is not None:
                        h5.create_dataset(f"series/{name}", shape=(0,), maxshape=(None,), chunks=(1024,),
                                          dtype=dtype)
                write_blocks(h5, self.comm, self.gather, "mesh", mesh_blocks(lat))
                self._views(h5, "mesh")
            else:
                self._add_missing_series(h5)
                self._truncate(h5, resume_step)
                # A run of format version 2 gains the views of its mesh and kept snapshots.
                self._views(h5, "mesh")
                for g in self._groups(h5):
                    self._views(h5, f"fields/{g}")
                self._attrs(h5, n_ranks=np.int64(self.size), percolated=False, config=sim_cfg.to_toml(),
                            format_version=np.int64(FORMAT_VERSION))

    # ------------------------------------------------------------ primitives
    @contextmanager
    def _file(self, mode: str = "a", nbytes: int = 0):
        """run.h5 open for one batch of writes of about ``nbytes`` (collective)."""
        with _EV_OUTPUT:
            check_room(self.path, nbytes + self._series_bytes(), self.comm)
            with agreed(self.path, self.comm):
                h5, self.gather = open_h5(self.path, mode, self.comm, reuse_freed_space=True)
                try:
                    yield h5
                finally:
                    close_h5(h5)

    def _series_bytes(self) -> int:
        """What the buffered series rows add, a new chunk of every series included."""
        return len(SERIES) * (8 * len(self._pending) + 8 * 1024) if self._pending else 0

    @staticmethod
    def _attrs(h5, **attrs):
        if h5 is not None:
            for k, v in attrs.items():
                h5.attrs[k] = v

    @staticmethod
    def _add_missing_series(h5) -> None:
        """A series added since the file was written (collective in mpio mode, where every rank sees
        the same file); restore_series then fills it from the checkpoint's history."""
        for name in SERIES:
            if h5 is not None and f"series/{name}" not in h5:
                h5.create_dataset(f"series/{name}", shape=(0,), maxshape=(None,), chunks=(1024,),
                                  dtype=np.int64 if name in INT_SERIES else np.float64)

    def _groups(self, h5) -> list[str]:
        """The snapshot groups under /fields, as rank 0 sees them (the same on every rank)."""
        return self.comm.bcast(sorted(h5["fields"]) if h5 is not None and "fields" in h5 else [], root=0)

    def _views(self, h5, group: str) -> None:
        """The flat views of ``group`` that run.xdmf names (2D; io/xdmf.py)."""
        if self.lat.dim == 2:
            write_views(h5, group, MESH_FIELDS if group == "mesh" else SNAPSHOT_FIELDS)

    def _truncate(self, h5, step: int) -> None:
        for g in self._groups(h5):
            if g == "final" or (g.startswith("step_") and int(g[5:]) > step):
                if h5 is not None:
                    drop_views(h5, f"fields/{g}")
                    del h5[f"fields/{g}"]

    def restore_series(self, series: dict) -> None:
        """Make ``/series`` hold exactly ``series`` (a restarted run's history, from its checkpoint)."""
        n = len(series["step"])
        with self._file() as h5:
            if self.rank == 0 and h5 is not None and "fields" in h5:
                times = dict(zip(series["step"], series["time"]))
                kept = sorted((int(g[5:]) for g in h5["fields"] if g.startswith("step_")))
                self._snaps = [(f"step_{k}", float(times[k]), h5[f"fields/step_{k}/saturation"].dtype.itemsize)
                               for k in kept if k in times]
            for name in SERIES:
                if h5 is None:
                    continue
                ds = h5[f"series/{name}"]
                ds.resize((n,))
                if self.rank == 0 and n:
                    ds[:] = np.asarray(series[name], dtype=ds.dtype)
        self._written = n
        self._pending.clear()
        self._write_xdmf(None)              # the snapshots kept, and no group the restart dropped

    # ------------------------------------------------------------ run-level API
    def _cast(self, blocks: dict) -> dict:
        return {name: (shape, ranges, data.astype(self.float_type, copy=False))
                for name, (shape, ranges, data) in blocks.items()}

    def initial(self, sim) -> None:
        blocks = self._cast(aperture_blocks(sim.lat, sim.state.r0))
        with self._file(nbytes=blocks_bytes(blocks)) as h5:
            write_blocks(h5, self.comm, self.gather, "fields/initial", blocks)

    def snapshot(self, group: str, sim) -> None:
        blocks = field_blocks(sim)
        blocks.update(aperture_blocks(sim.lat, sim.state.r))
        blocks = self._cast(blocks)
        with self._file(nbytes=blocks_bytes(blocks) + len(SNAPSHOT_FIELDS) * DATASET_OVERHEAD) as h5:
            write_blocks(h5, self.comm, self.gather, f"fields/{group}", blocks)
            self._views(h5, f"fields/{group}")
            self._write_rows(h5)
        if group.startswith("step_"):
            self._snaps = [sn for sn in self._snaps if sn[0] != group] + \
                [(group, sim.state.time, np.dtype(self.float_type).itemsize)]
        self._write_xdmf(sim.state.time if group == "final" else None)

    def _write_xdmf(self, final_time: float | None) -> None:
        """``run.xdmf`` beside ``run.h5``, rewritten atomically (see :func:`xdmf_text`), with the
        final fields (at ``final_time``) when they differ from the last snapshot."""
        snaps = list(self._snaps)
        if final_time is not None and not (snaps and snaps[-1][1] == final_time):
            snaps.append(("final", final_time, np.dtype(self.float_type).itemsize))
        path = os.path.join(self.directory, "run.xdmf")
        text = xdmf_text(self.lat.n, os.path.basename(self.path), snaps, self.lat.dim)
        check_room(path, len(text), self.comm)
        with agreed(path, self.comm):
            if self.rank == 0:
                replace_text(path, text)        # or the previous run.xdmf stays as it was

    def append_series(self, row: dict) -> None:
        self._pending.append(row)
        if len(self._pending) >= self.SERIES_BATCH:
            self.flush()

    def _write_rows(self, h5) -> None:
        if not self._pending:
            return
        n0, n1 = self._written, self._written + len(self._pending)
        for name in SERIES:
            if h5 is None:
                continue
            ds = h5[f"series/{name}"]
            ds.resize((n1,))
            if self.rank == 0:
                ds[n0:n1] = np.array([r[name] for r in self._pending], dtype=ds.dtype)
        self._written = n1
        self._pending.clear()

    def flush(self) -> None:
        """Write the buffered series rows."""
        if self._pending:
            with self._file() as h5:
                self._write_rows(h5)

    def close(self, sim=None, peak_memory: int = 0) -> None:
        """Write what is buffered and, with ``sim``, the final fields, the percolation flag and the
        peak resident memory [bytes, all ranks] (the largest of the run's parts, after restarts)."""
        if sim is not None:
            self.snapshot("final", sim)
            with self._file() as h5:
                before = self.comm.bcast(int(h5.attrs.get("peak_memory", 0)) if h5 is not None and self.rank == 0
                                         else None, root=0)
                self.peak_memory = max(before, int(peak_memory))
                self._attrs(h5, percolated=bool(sim.state.percolated), peak_memory=np.int64(self.peak_memory))
        self.flush()
