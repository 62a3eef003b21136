"""HDF5 output: time series and field snapshots in natural (global) order.

Layout (docs/file-format.md): file attributes ``format_version, config, percolated, n_ranks``;
``/series/<name>`` one row per completed step; ``/fields/<group>/<name>`` arrays indexed ``[j, i]``
(``[k, j, i]`` on the cubic lattice).
Under mpirun with an MPI-enabled h5py every rank writes its own block of each field (driver
``mpio``); no rank holds a global field.  On one process the file is written serially.  When h5py
lacks MPI but several ranks run, blocks are gathered to rank 0 (a fallback, announced once).
"""
from __future__ import annotations

import os
from contextlib import contextmanager

import h5py
import numpy as np
from petsc4py import PETSc

from .config import FORMAT_VERSION
from .simulation import INT_SERIES, SERIES

_EV_OUTPUT = PETSc.Log.Event("hmpnm.output")


def field_blocks(sim) -> dict:
    """Owned blocks of the output fields: name -> (global shape, index ranges, array), the ranges
    one (start, end) per leading axis of the global shape, in numpy order ([k,] j, i)."""
    lat, st = sim.lat, sim.state
    n, dim = lat.n, lat.dim
    pores, nodes = (n,) * dim, (n + 1,) * dim
    out = {"saturation": (pores, lat.pore_ranges, lat.pores(st.s).copy()),
           "pressure": (pores, lat.pore_ranges, lat.pores(st.p).copy())}
    out["displacement"] = (nodes, lat.node_ranges, lat.nodes(st.u).copy())
    if dim == 2:
        # (u_x, u_y, 0): ParaView's "Warp By Vector" wants three components (run.xdmf points here).
        u3 = np.zeros(lat.node_shape + (3,))
        u3[..., :2] = out["displacement"][2]
        out["displacement_xyz"] = (nodes, lat.node_ranges, u3)
    springs = sim.mechanics.spring_fields(st.u) if sim.mechanics is not None else None
    for d in range(dim):
        # The springs along d from the owned nodes with index < N along d.
        rng = tuple((s, min(e, n)) if ax == dim - 1 - d else (s, e) for ax, (s, e) in enumerate(lat.node_ranges))
        shape = tuple(n if ax == dim - 1 - d else n + 1 for ax in range(dim))
        h = springs[d] if springs is not None else np.zeros(tuple(e - s for s, e in rng))
        out["contraction_" + "xyz"[d]] = (shape, rng, h)
    return out


def aperture_blocks(lat, rvec, suffix="") -> dict:
    """The aperture grid of the throats along each axis of a throat vector (2D: aperture_x (N, N-1),
    aperture_y (N-1, N); 3D: aperture_x (N, N, N-1), ... aperture_z (N-1, N, N))."""
    n, dim = lat.n, lat.dim
    r = lat.throats(rvec)
    out = {}
    for d in range(dim):
        ax = dim - 1 - d
        rng = tuple((s, min(e, n - 1)) if a == ax else (s, e) for a, (s, e) in enumerate(lat.pore_ranges))
        shape = tuple(n - 1 if a == ax else n for a in range(dim))
        keep = tuple(slice(0, e - s) for s, e in rng)
        out["aperture_" + "xyz"[d] + suffix] = (shape, rng, r[keep + (d,)].copy())
    return out


def open_h5(path: str, mode: str, comm, reuse_freed_space: bool = False):
    """Open an HDF5 file for collective use: mpio driver when several ranks run and h5py has MPI,
    else on rank 0 only (other ranks get None).  Returns (handle, gather) where gather says that
    blocks must be sent to rank 0.

    HDF5's own file locking is off: a reader (``hmpnm info``, ParaView) that holds run.h5 open
    would otherwise make the job's next write fail, and MPI-IO takes no HDF5 lock anyway.  Two
    writers are kept apart by the run directory's lock (rundir.py).

    ``reuse_freed_space`` (for a file created with mode "w" that later drops data: run.h5) keeps
    HDF5's free-space records in the file, so that space freed in one open (the "final" fields of
    a stopped run, deleted when it is restarted) is reused by a later open.  Without them HDF5
    forgets freed space at close: the 1024 x 1024 run's run.h5, stopped and restarted a dozen
    times, held 345 MB of data in 832 MB.  Such a file needs HDF5 >= 1.10 to read.  The records are
    written at close: a writer must not flush() such a file and keep it open (a process killed
    after a flush left a file that opened read-only but not for writing, with h5py 3.7 and HDF5
    1.10.8).  Records damaged all the same (by a kill inside the close, or a truncated file) are
    found by a restart (check_run_file), which then rebuilds the file."""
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


class OutputError(OSError):
    """The output directory or file cannot be written (exit code 2)."""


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


def mesh_blocks(lat) -> dict:
    """The lattice as a mesh for ParaView, written once per file.  2D: ``nodes_xy`` ((N+1), (N+1), 2)
    the grain centres [m] and ``quadrilaterals`` (N, N, 4) the four node numbers (``i + (N+1) j``,
    counter-clockwise from the lower left) of each pore cell.  3D: ``nodes_xyz`` ((N+1)^3, 3), the
    points of a structured grid whose cells are the pores (no connectivity needed)."""
    n, l = lat.n, lat.l
    coords = [lat.owned(c) * l for c in lat.node_coords]
    if lat.dim == 3:
        return {"nodes_xyz": ((n + 1,) * 3, lat.node_ranges, np.stack(coords, axis=-1).astype(np.float64))}
    xy = np.stack(coords, axis=-1).astype(np.float64)
    I, J = lat.owned(lat.I), lat.owned(lat.J)
    node = lambda i, j: i + (n + 1) * j
    quads = np.stack([node(I, J), node(I + 1, J), node(I + 1, J + 1), node(I, J + 1)], axis=-1).astype(np.int64)
    return {"nodes_xy": ((n + 1, n + 1), lat.node_ranges, xy),
            "quadrilaterals": ((n, n), lat.pore_ranges, quads)}


def xdmf_text(n: int, h5name: str, snapshots, dim: int = 2) -> str:
    """``run.xdmf``: a temporal collection with one grid per snapshot ``(group, time, bytes)``,
    ``bytes`` the size of its floats (8 or 4, ``output.precision``).

    2D: every grid is the quadrilateral mesh of /mesh (XY geometry, so ParaView puts the lattice in
    the x-y plane), with the pores as cells (saturation, pressure) and the grains as points
    (displacement as a 3-vector (u_x, u_y, 0), so that Warp By Vector keeps the nodes in the plane).
    3D: a structured grid (3DSMesh) on /mesh/nodes_xyz, the pores its cells, the grains its points.
    Checked with Debian's ParaView 5.11, both its XDMF Reader and Xdmf3ReaderS (tests/test_paraview.py)."""
    cells, points = n ** dim, (n + 1) ** dim
    if dim == 3:
        # ParaView's XDMF (2) reader wants the datasets' full shapes on a structured grid.
        cells, points = f"{n} {n} {n}", f"{n + 1} {n + 1} {n + 1}"

    def item(path, dims, number="Float", precision=8):
        return (f'<DataItem Dimensions="{dims}" NumberType="{number}" Precision="{precision}" Format="HDF">'
                f'{h5name}:{path}</DataItem>')
    if dim == 3:
        topology = f'<Topology TopologyType="3DSMesh" Dimensions="{points}"/>'
        geometry = f'<Geometry GeometryType="XYZ">{item("/mesh/nodes_xyz", f"{points} 3")}</Geometry>'
        vector = "displacement"
    else:
        topology = (f'<Topology TopologyType="Quadrilateral" NumberOfElements="{cells}">'
                    f'{item("/mesh/quadrilaterals", f"{cells} 4", "Int")}</Topology>')
        geometry = f'<Geometry GeometryType="XY">{item("/mesh/nodes_xy", f"{points} 2")}</Geometry>'
        vector = "displacement_xyz"
    grids = []
    for group, t, b in snapshots:
        f = f"/fields/{group}"
        grids.append(f'''   <Grid Name="{group}" GridType="Uniform">
    <Time Value="{t!r}"/>
    {topology}
    {geometry}
    <Attribute Name="saturation" AttributeType="Scalar" Center="Cell">{item(f + "/saturation", cells, precision=b)}</Attribute>
    <Attribute Name="pressure" AttributeType="Scalar" Center="Cell">{item(f + "/pressure", cells, precision=b)}</Attribute>
    <Attribute Name="displacement" AttributeType="Vector" Center="Node">{item(f + "/" + vector, f"{points} 3", precision=b)}</Attribute>
   </Grid>''')
    return ('<?xml version="1.0" ?>\n<Xdmf Version="3.0">\n <Domain>\n'
            '  <Grid Name="hmpnm" GridType="Collection" CollectionType="Temporal">\n'
            + "\n".join(grids) + "\n  </Grid>\n </Domain>\n</Xdmf>\n")


def check_run_file(path: str) -> str | None:
    """Why ``path`` cannot be continued by a restart (None if it can): unreadable or truncated
    (a job killed while writing it), of another format version, or lacking a part.  Every dataset's
    last element and every attribute is read, so damage in the middle of the file is found too,
    and so are the free-space records that a write reads."""
    if not os.path.isfile(path):
        return "it does not exist"
    try:
        with h5py.File(path, "r", locking=False) as h5:
            version = h5.attrs.get("format_version")
            if version is None or int(version) != FORMAT_VERSION:
                return f"it has format version {version}, this program writes {FORMAT_VERSION}"
            missing = [name for name in [f"series/{s}" for s in SERIES] + ["mesh", "fields/initial"]
                       if name not in h5]
            if missing:
                return f"it lacks {', '.join(missing)}"

            def probe(name, obj):
                list(obj.attrs.values())
                if isinstance(obj, h5py.Dataset) and obj.size:
                    obj[tuple(s - 1 for s in obj.shape)]
            h5.visititems(probe)
            # The free-space records (open_h5's reuse_freed_space) are written at close, at the end
            # of the file, and read only when a writer allocates: damaged, the file opens and reads
            # but the restart's first write fails, with a traceback on every rank (seen after a
            # kill -9 and a truncation, 1 in 25 runs of the random kill test's sequence).  Their
            # header is read here; damage to the sections alone is not found (H5Fget_free_sections,
            # which h5py does not wrap, crashed HDF5 1.10.8 on such a file).
            try:
                h5.id.get_freespace()
            except Exception as exc:
                return f"its free-space records cannot be read ({exc})"
    except Exception as exc:            # h5py raises OSError, KeyError, RuntimeError, ... on damage
        return f"it cannot be read ({type(exc).__name__}: {exc})"
    return None


class Writer:
    """Owns ``DIR/run.h5`` for the duration of a run (all methods are collective).

    The file is opened for each batch of writes (series rows, a snapshot) and closed right after,
    so that between batches it is complete and consistent on disk: a job killed at a random moment
    (SIGKILL, a node failure) leaves a readable run.h5 unless the kill falls inside a write, and
    ``hmpnm info`` or ParaView can read it while the job runs."""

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
        with self._file("w" if self.created else "a") as h5:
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
            else:
                self._truncate(h5, resume_step)
                self._attrs(h5, n_ranks=np.int64(self.size), percolated=False, config=sim_cfg.to_toml())

    # ------------------------------------------------------------ primitives
    @contextmanager
    def _file(self, mode: str = "a"):
        with _EV_OUTPUT:
            h5, self.gather = open_h5(self.path, mode, self.comm, reuse_freed_space=True)
            try:
                yield h5
            finally:
                if h5 is not None:
                    h5.close()

    @staticmethod
    def _attrs(h5, **attrs):
        if h5 is not None:
            for k, v in attrs.items():
                h5.attrs[k] = v

    def _truncate(self, h5, step: int) -> None:
        names = self.comm.bcast(sorted(h5["fields"]) if h5 is not None and "fields" in h5 else [], root=0)
        for g in names:
            if g == "final" or (g.startswith("step_") and int(g[5:]) > step):
                if h5 is not None:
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
        with self._file() as h5:
            write_blocks(h5, self.comm, self.gather, "fields/initial",
                         self._cast(aperture_blocks(sim.lat, sim.state.r0)))

    def snapshot(self, group: str, sim) -> None:
        blocks = field_blocks(sim)
        blocks.update(aperture_blocks(sim.lat, sim.state.r))
        blocks = self._cast(blocks)
        with self._file() as h5:
            write_blocks(h5, self.comm, self.gather, f"fields/{group}", blocks)
            self._write_rows(h5)
        if group.startswith("step_"):
            self._snaps = [sn for sn in self._snaps if sn[0] != group] + \
                [(group, sim.state.time, np.dtype(self.float_type).itemsize)]
        self._write_xdmf(sim.state.time if group == "final" else None)

    def _write_xdmf(self, final_time: float | None) -> None:
        """``run.xdmf`` beside ``run.h5``, rewritten atomically (see :func:`xdmf_text`), with the
        final fields (at ``final_time``) when they differ from the last snapshot."""
        if self.rank != 0:
            return
        snaps = list(self._snaps)
        if final_time is not None and not (snaps and snaps[-1][1] == final_time):
            snaps.append(("final", final_time, np.dtype(self.float_type).itemsize))
        tmp = os.path.join(self.directory, "run.xdmf.tmp")
        with open(tmp, "w") as fh:
            fh.write(xdmf_text(self.lat.n, os.path.basename(self.path), snaps, self.lat.dim))
        os.replace(tmp, os.path.join(self.directory, "run.xdmf"))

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
