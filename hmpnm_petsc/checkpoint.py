"""Checkpoint and restart (DESIGN.md "Runs, output, restart").

A checkpoint is ``DIR/checkpoints/ckpt_<step>.h5`` plus ``ckpt_<step>.h5.sha256``.  It holds the
complete state in natural (global) order, so a run restarts on any number of ranks: saturation,
trapped flags, pressure (also the warm start of the next pressure solve), current and initial
throat radii, grain displacements (the warm start of the mechanics), the scalars of the state, the
series so far, the resolved configuration and the format version.  The disorder draw is a pure
function of (seed, throat index) and the initial radii are stored anyway, so no random state exists.

Atomic write: the file is written under a temporary name, fsync'ed and renamed; then its SHA-256 is
written the same way.  A checkpoint is valid only if both exist and the digest matches, so a job
killed while writing leaves the previous checkpoint as the latest valid one.

Exact continuation: GAMG reuses its interpolation from earlier steps, which a restarted run cannot
know.  Both solvers therefore drop their preconditioners right after each checkpoint, so that an
uninterrupted run and a restarted one build the same preconditioners from the same matrices.
"""
from __future__ import annotations

import glob
import hashlib
import os

import h5py
import numpy as np
from petsc4py import PETSc

from .config import Config, ConfigError
from .output import make_directory, open_h5, read_blocks, write_blocks

CHECKPOINT_VERSION = 1
_EV_CKPT = PETSc.Log.Event("hmpnm.checkpoint")


class CheckpointError(ConfigError):
    """A checkpoint that cannot be used (exit code 2)."""


def _state_blocks(sim) -> dict:
    lat, st = sim.lat, sim.state
    n = lat.n
    rows, cols = (lat.ys, lat.ye), (lat.xs, lat.xe)
    nrows, ncols = (lat.nys, lat.nye), (lat.nxs, lat.nxe)
    r, r0 = lat.throats(st.r), lat.throats(st.r0)
    pore = lambda a: ((n, n), rows, cols, np.ascontiguousarray(a))
    return {"saturation": pore(lat.pores(st.s)), "trapped": pore(lat.pores(st.trapped)),
            "pressure": pore(lat.pores(st.p)),
            "radius_east": pore(r[..., 0]), "radius_north": pore(r[..., 1]),
            "radius0_east": pore(r0[..., 0]), "radius0_north": pore(r0[..., 1]),
            "displacement": ((n + 1, n + 1), nrows, ncols, st.u.getArray().reshape(lat.nny, lat.nnx, 2).copy())}


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def _fsync(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_checkpoint(sim, directory: str, keep: int) -> str:
    """Write a checkpoint of ``sim`` into ``directory`` (collective); keep the newest ``keep``."""
    _EV_CKPT.begin()
    comm = sim.lat.mpi
    rank = comm.Get_rank()
    st = sim.state
    final = os.path.join(directory, f"ckpt_{st.step:09d}.h5")
    tmp = final + ".tmp"
    make_directory(directory, comm)
    wall = sim.wall_time()                    # collective: before any rank-0-only branch
    h5, gather = open_h5(tmp, "w", comm)
    write_blocks(h5, comm, gather, "state", _state_blocks(sim))
    if h5 is not None:
        h5.attrs.update(dict(checkpoint_version=np.int64(CHECKPOINT_VERSION), config=sim.cfg.to_toml(),
                             step=np.int64(st.step), time=st.time, p_in=st.p_in, percolated=st.percolated,
                             produced_volume=st.produced_volume, wall_time=wall,
                             n_ranks=np.int64(comm.Get_size())))
        for name, values in sim.series.items():
            ds = h5.create_dataset(f"series/{name}", shape=(len(values),),
                                   dtype=np.int64 if isinstance(values[0] if values else 0, (int, np.integer))
                                   else np.float64)
            if rank == 0 and values:
                ds[:] = np.asarray(values)
        h5.close()
    comm.Barrier()
    if rank == 0:
        _fsync(tmp)
        os.replace(tmp, final)
        with open(final + ".sha256.tmp", "w") as fh:
            fh.write(_sha256(final) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(final + ".sha256.tmp", final + ".sha256")
        _fsync(directory)
        for old in sorted(glob.glob(os.path.join(directory, "ckpt_*.h5")))[:-keep]:
            for f in (old, old + ".sha256"):
                if os.path.exists(f):
                    os.remove(f)
    comm.Barrier()
    sim.reset_preconditioners()
    _EV_CKPT.end()
    return final


def discard_after(directory: str, step: int, comm) -> None:
    """Delete the checkpoints of steps after ``step`` (a restart from an older one abandons them)."""
    if comm.Get_rank() == 0:
        for path in glob.glob(os.path.join(directory, "ckpt_*.h5")):
            try:
                later = int(os.path.basename(path)[5:14]) > step
            except ValueError:
                continue
            if later:
                for f in (path, path + ".sha256"):
                    if os.path.exists(f):
                        os.remove(f)
    comm.Barrier()


# ---------------------------------------------------------------- restart (rank 0 validates)
def validate(path: str) -> dict:
    """Check one checkpoint file; return its attributes, or raise CheckpointError saying why."""
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint not found: {path}")
    digest_file = path + ".sha256"
    if not os.path.isfile(digest_file):
        raise CheckpointError(f"checkpoint {path} is incomplete (no {os.path.basename(digest_file)})")
    with open(digest_file) as fh:
        expected = fh.read().strip()
    if _sha256(path) != expected:
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated (SHA-256 mismatch)")
    try:
        with h5py.File(path, "r") as h5:
            attrs = dict(h5.attrs)
            if "state" not in h5 or "series" not in h5:
                raise CheckpointError(f"checkpoint {path} lacks its state or series")
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} cannot be read: {exc}") from None
    version = int(attrs.get("checkpoint_version", -1))
    if version != CHECKPOINT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {version}, this program reads "
                              f"{CHECKPOINT_VERSION}")
    return attrs


def find_checkpoint(path: str) -> tuple[str, list[str]]:
    """The checkpoint to restart from: ``path`` itself if it is a file, else the newest valid one in
    ``path/checkpoints`` (or ``path``).  Returns (file, notes about skipped invalid ones)."""
    if os.path.isfile(path):
        validate(path)
        return path, []
    directory = os.path.join(path, "checkpoints") if os.path.isdir(os.path.join(path, "checkpoints")) else path
    if not os.path.isdir(directory):
        raise CheckpointError(f"no checkpoint directory at {path}")
    notes = []
    for cand in sorted(glob.glob(os.path.join(directory, "ckpt_*.h5")), reverse=True):
        try:
            validate(cand)
            return cand, notes
        except CheckpointError as exc:
            notes.append(f"skipped {exc}")
    raise CheckpointError(f"no valid checkpoint in {directory}" + (f" ({'; '.join(notes)})" if notes else ""))


def check_compatible(ckpt_cfg: Config, cfg: Config, path: str) -> None:
    """A restart may change how long to run, output and solver settings, not the physics."""
    for section in ("lattice", "fluids", "injection", "mechanics"):
        a, b = getattr(ckpt_cfg, section), getattr(cfg, section)
        if a != b:
            diff = [k for k in a.__dataclass_fields__ if getattr(a, k) != getattr(b, k)]
            raise CheckpointError(f"checkpoint {path} is from another configuration: "
                                  + ", ".join(f"{section}.{k} = {getattr(a, k)!r} there, {getattr(b, k)!r} here"
                                              for k in diff))


def load_state(path: str, lat, state) -> dict:
    """Fill ``state`` (a fresh State on ``lat``) from checkpoint ``path``; return the series."""
    n = lat.n
    rows, cols = (lat.ys, lat.ye), (lat.xs, lat.xe)
    blocks = read_blocks(path, "state", {k: (rows, cols) for k in (
        "saturation", "trapped", "pressure", "radius_east", "radius_north", "radius0_east", "radius0_north")})
    disp = read_blocks(path, "state", {"displacement": ((lat.nys, lat.nye), (lat.nxs, lat.nxe))})["displacement"]
    lat.pores(state.s)[:] = blocks["saturation"]
    lat.pores(state.trapped)[:] = blocks["trapped"]
    lat.pores(state.p)[:] = blocks["pressure"]
    r, r0 = lat.throats(state.r), lat.throats(state.r0)
    r[..., 0], r[..., 1] = blocks["radius_east"], blocks["radius_north"]
    r0[..., 0], r0[..., 1] = blocks["radius0_east"], blocks["radius0_north"]
    state.u.getArray()[:] = disp.ravel()
    for v in (state.s, state.trapped, state.p, state.r, state.r0, state.u):
        v.assemble()
    with h5py.File(path, "r") as h5:
        a = h5.attrs
        state.step, state.time, state.p_in = int(a["step"]), float(a["time"]), float(a["p_in"])
        state.percolated, state.produced_volume = bool(a["percolated"]), float(a["produced_volume"])
        series = {k: h5["series"][k][:].tolist() for k in h5["series"]}
        wall = float(a["wall_time"])
    assert n == lat.n
    return {"series": series, "wall_time": wall}
