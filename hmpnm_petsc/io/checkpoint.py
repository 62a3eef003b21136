"""Checkpoint and restart (docs/file-format.md, "Checkpoints"; docs/running.md, "Long runs and batch jobs").

A checkpoint is ``DIR/checkpoints/ckpt_<step>.h5`` plus ``ckpt_<step>.h5.sha256``.  It holds the
complete state in natural (global) order, so a run restarts on any number of ranks: saturation,
trapped flags, pressure (also the warm start of the next pressure solve), current and initial
throat radii, grain displacements (the warm start of the mechanics), the scalars of the state, the
series so far, the resolved configuration and the format version.  The disorder draw is a pure
function of (seed, throat index) and the initial radii are stored anyway, so no random state exists.

Atomic write: the file is written under a temporary name, fsync'ed and renamed; then its SHA-256 is
written the same way.  A checkpoint is valid only if both exist and the digest matches, so a job
killed while writing leaves the previous checkpoint as the latest valid one.

Exact continuation: the pressure preconditioner is kept across steps and rebuilt by a policy
(flow.py), and the open-set guess uses the previous step's full pores.  Neither is part of the
physical state, so a checkpoint also stores the pressure solver's memory (the matrix its
preconditioner was built from, the policy's counters, the previous full pores) and a restart
rebuilds the same preconditioner from it.  Writing a checkpoint changes nothing in the running
solvers, so a run's numbers do not depend on when, or whether, checkpoints were written.
Version 1 checkpoints (without that memory) are still read; such a restart builds a fresh
preconditioner and agrees with the original run to solver tolerance only.
"""
from __future__ import annotations

import glob
import hashlib
import os

import h5py
import numpy as np
from petsc4py import PETSc

from ..core.config import Config
from ..core.errors import InputError, WriteError
from .h5 import (DATASET_OVERHEAD, agreed, blocks_bytes, check_room, close_h5, make_directory, open_h5,
                 read_blocks, write_blocks)
from .series import INT_SERIES, SERIES

CHECKPOINT_VERSION = 3          #: 2 added /solver (the pressure solver's memory); 3 named the radii aperture_x, ...
READABLE_VERSIONS = (1, 2, 3)
_EV_CKPT = PETSc.Log.Event("hmpnm.checkpoint")


class CheckpointError(InputError):
    """A checkpoint that cannot be used (exit code 2)."""


AXES = "xyz"
#: Versions 1 and 2 named the throat on a pore's upper face along x, y, z by its face.
_OLD_FACES = ("east", "north", "top")


def _aperture_names(version: int, dim: int) -> tuple[list[str], list[str]]:
    """The state datasets of the current and the initial throat radii [m], axis by axis."""
    if version >= 3:
        return [f"aperture_{x}" for x in AXES[:dim]], [f"aperture0_{x}" for x in AXES[:dim]]
    return [f"radius_{f}" for f in _OLD_FACES[:dim]], [f"radius0_{f}" for f in _OLD_FACES[:dim]]


def _state_blocks(sim) -> dict:
    lat, st = sim.lat, sim.state
    pores = (lat.n,) * lat.dim
    r, r0 = lat.throats(st.r), lat.throats(st.r0)
    pore = lambda a: (pores, lat.pore_ranges, np.ascontiguousarray(a))
    out = {"saturation": pore(lat.pores(st.s)), "trapped": pore(lat.pores(st.trapped)),
           "pressure": pore(lat.pores(st.p))}
    now, initial = _aperture_names(CHECKPOINT_VERSION, lat.dim)
    for d, name in enumerate(now):
        out[name] = pore(r[..., d])
    for d, name in enumerate(initial):
        out[name] = pore(r0[..., d])
    out["displacement"] = ((lat.n + 1,) * lat.dim, lat.node_ranges, lat.nodes(st.u).copy())
    out.update(_shear_blocks(lat, st))
    return out


def _shear_blocks(lat, st) -> dict:
    """The bonds and tangential references (with shear: docs/model.md 14), node by node."""
    out = {}
    for name, vec in (("bond", st.bond), ("shear_ref", st.shear_ref)):
        if vec is not None:
            dof = vec.getLocalSize() // max(int(np.prod(lat.node_shape)), 1)
            out[name] = ((lat.n + 1,) * lat.dim, lat.node_ranges, vec.getArray().reshape(lat.node_shape + (dof,)).copy())
    return out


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


def _solver_blocks(sim) -> tuple[dict, dict, np.ndarray | None]:
    """The pressure solver's memory as owned field blocks, attributes and the super-node row."""
    lat, flow = sim.lat, sim.flow
    mem = flow.memory()
    pores = (lat.n,) * lat.dim
    attrs = dict(flow_rebuild=bool(mem["rebuild"]), flow_rebuild_tight=bool(mem["rebuild_tight"]),
                 flow_ref_its=np.int64(mem["ref_its"]),
                 flow_pc_setups_total=np.int64(mem["pc_setups"]), flow_has_pc=mem["pc_matrix"] is not None)
    blocks = {}
    if mem["last_full"] is not None:
        blocks["flow_last_full"] = (pores, lat.pore_ranges, lat.owned(mem["last_full"]).astype(np.float64))
    long_values = None
    if mem["pc_matrix"] is not None:
        slots, long_values = flow.pattern.slot_form(mem["pc_matrix"])
        blocks["flow_pc_matrix"] = (pores, lat.pore_ranges,
                                    np.stack([v.reshape(lat.shape) for v in slots], axis=-1))
        # The super-node row lives on one rank; the others contribute zeros to an exact sum.
        m = len(flow.system.ext) + 1              # [P_in itself, every external neighbour]
        mine = long_values if flow.system.rep_local is not None else np.zeros(m)
        long_values = np.empty(m)
        lat.mpi.Allreduce(np.ascontiguousarray(mine, dtype=np.float64), long_values)
    mech = sim.mechanics
    if mech is not None and mech.keeps_pc:
        m = mech.memory()
        attrs.update(mech_rebuild=bool(m["rebuild"]), mech_ref_its=float(m["ref_its"]),
                     mech_pc_setups_total=np.int64(m["pc_setups"]), mech_has_pc=m["pc_values"] is not None)
        if m["pc_values"] is not None:
            slots, _ = mech.network.pattern.slot_form(m["pc_values"])
            per_node = lat.node_shape + (lat.dim,)
            blocks["mech_pc_matrix"] = ((lat.n + 1,) * lat.dim, lat.node_ranges,
                                        np.stack([v.reshape(per_node) for v in slots], axis=-1)
                                        .reshape(lat.node_shape + (-1,)))
    return blocks, attrs, long_values


def _write_attrs_and_series(h5, sim, series, wall_time, solver_attrs, long_values, rank) -> None:
    st, comm = sim.state, sim.lat.mpi
    h5.attrs.update(dict(checkpoint_version=np.int64(CHECKPOINT_VERSION), config=sim.cfg.to_toml(),
                         step=np.int64(st.step), time=st.time, p_in=st.p_in, percolated=st.percolated,
                         produced_volume=st.produced_volume, wall_time=wall_time,
                         n_ranks=np.int64(comm.Get_size()), steady=sim.flags()["steady"],
                         warned=",".join(sim.flags()["warned"]), **solver_attrs))
    if long_values is not None:
        ds = h5.create_dataset("solver/flow_pc_long", shape=long_values.shape, dtype=np.float64)
        if rank == 0:
            ds[:] = long_values
    for name, values in series.items():
        ds = h5.create_dataset(f"series/{name}", shape=(len(values),),
                               dtype=np.int64 if name in INT_SERIES else np.float64)
        if rank == 0 and values:
            ds[:] = np.asarray(values)


def write_checkpoint(sim, series: dict, wall_time: float, directory: str, keep: int) -> str:
    """Write a checkpoint of ``sim`` with its ``series`` and ``wall_time`` [s] into ``directory``
    (collective); keep the newest ``keep``.  It only reads the simulation: the run goes on exactly
    as it would have without it."""
    with _EV_CKPT:
        comm = sim.lat.mpi
        rank = comm.Get_rank()
        st = sim.state
        final = os.path.join(directory, f"ckpt_{st.step:09d}.h5")
        tmp = final + ".tmp"
        make_directory(directory, comm, running=True)
        solver_blocks, solver_attrs, long_values = _solver_blocks(sim)
        state_blocks = _state_blocks(sim)
        history = sum(len(values) for values in series.values()) * 8 + len(series) * DATASET_OVERHEAD
        check_room(tmp, blocks_bytes(state_blocks) + blocks_bytes(solver_blocks) + history, comm)
        try:
            with agreed(tmp, comm):
                h5, gather = open_h5(tmp, "w", comm)
                try:
                    write_blocks(h5, comm, gather, "state", state_blocks)
                    write_blocks(h5, comm, gather, "solver", solver_blocks)
                    if h5 is not None:
                        _write_attrs_and_series(h5, sim, series, wall_time, solver_attrs, long_values, rank)
                finally:
                    close_h5(h5)
            # Rank 0 makes it the newest checkpoint: renamed only once complete and synced, its
            # digest beside it, and only then are the oldest removed.
            with agreed(final, comm):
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
        except WriteError:
            # The half-written file goes (it holds the space a user needs back); the checkpoints
            # before it are untouched, and one without its digest is never restarted from.
            if rank == 0:
                for f in (tmp, final + ".sha256.tmp"):
                    if os.path.exists(f):
                        os.remove(f)
            raise
        comm.Barrier()
    return final


def newest_complete(directory: str) -> str | None:
    """The newest checkpoint of ``directory`` that has its digest (not verified: a message's hint)."""
    done = [p for p in glob.glob(os.path.join(directory, "ckpt_*.h5")) if os.path.isfile(p + ".sha256")]
    return max(done, key=lambda p: _step_of(p) or -1) if done else None


def _step_of(path: str) -> int | None:
    try:
        return int(os.path.basename(path)[5:14])
    except ValueError:
        return None


def set_aside_after(directory: str, step: int, comm) -> list[str]:
    """Move the checkpoints of steps after ``step`` into ``directory/abandoned/`` (a restart from
    an older one abandons them: they must never be restarted from by mistake, and are not the
    program's to delete).  Returns the moved names (on rank 0)."""
    moved = []
    if comm.Get_rank() == 0:
        later = [p for p in glob.glob(os.path.join(directory, "ckpt_*.h5"))
                 if (_step_of(p) or -1) > step]
        if later:
            target = os.path.join(directory, "abandoned")
            os.makedirs(target, exist_ok=True)
            for path in sorted(later):
                for f in (path, path + ".sha256"):
                    if os.path.exists(f):
                        os.replace(f, os.path.join(target, os.path.basename(f)))
                moved.append(os.path.basename(path))
        for stale in glob.glob(os.path.join(directory, "ckpt_*.tmp")):   # a write cut short by a kill
            os.remove(stale)
    comm.Barrier()
    return moved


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
        with h5py.File(path, "r", locking=False) as h5:
            attrs = dict(h5.attrs)
            if "state" not in h5 or "series" not in h5:
                raise CheckpointError(f"checkpoint {path} lacks its state or series")
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} cannot be read: {exc}") from None
    version = int(attrs.get("checkpoint_version", -1))
    if version not in READABLE_VERSIONS:
        raise CheckpointError(f"checkpoint {path} has format version {version}, this program reads "
                              f"{' and '.join(map(str, READABLE_VERSIONS))}")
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
    """Fill ``state`` (a fresh State on ``lat``) from checkpoint ``path``; return the series, the
    wall time, the pressure solver's memory (None for a version 1 checkpoint) and the mechanics
    solver's (None where it kept no preconditioner)."""
    with h5py.File(path, "r", locking=False) as h5:
        version = int(h5.attrs["checkpoint_version"])
    now, initial = _aperture_names(version, lat.dim)
    names = ["saturation", "trapped", "pressure"] + now + initial
    blocks = read_blocks(path, "state", {k: lat.pore_ranges for k in names})
    disp = read_blocks(path, "state", {"displacement": lat.node_ranges})["displacement"]
    lat.pores(state.s)[:] = blocks["saturation"]
    lat.pores(state.trapped)[:] = blocks["trapped"]
    lat.pores(state.p)[:] = blocks["pressure"]
    r, r0 = lat.throats(state.r), lat.throats(state.r0)
    for d in range(lat.dim):
        r[..., d] = blocks[now[d]]
        r0[..., d] = blocks[initial[d]]
    state.u.getArray()[:] = disp.ravel()
    for name in ("bond", "shear_ref"):
        vec = getattr(state, name)
        if vec is not None:
            vec.getArray()[:] = read_blocks(path, "state", {name: lat.node_ranges})[name].ravel()
            vec.assemble()
    for v in (state.s, state.trapped, state.p, state.r, state.r0, state.u):
        v.assemble()
    with h5py.File(path, "r", locking=False) as h5:
        a = h5.attrs
        state.step, state.time, state.p_in = int(a["step"]), float(a["time"]), float(a["p_in"])
        state.percolated, state.produced_volume = bool(a["percolated"]), float(a["produced_volume"])
        series = {k: h5["series"][k][:].tolist() for k in h5["series"]}
        k = len(series["step"])
        for name in SERIES:                   # a series added since the checkpoint was written
            series.setdefault(name, [0] * k if name in INT_SERIES else [float("nan")] * k)
        wall = float(a["wall_time"])
        flags = {"steady": bool(a.get("steady", False)),
                 "warned": [w for w in str(a.get("warned", "")).split(",") if w]}
        memory = None
        if int(a["checkpoint_version"]) >= 2:
            memory = {"rebuild": bool(a["flow_rebuild"]), "ref_its": int(a["flow_ref_its"]),
                      "rebuild_tight": bool(a.get("flow_rebuild_tight", False)),
                      "pc_setups": int(a["flow_pc_setups_total"]), "has_pc": bool(a["flow_has_pc"]),
                      "has_last_full": "solver/flow_last_full" in h5,
                      "long": h5["solver/flow_pc_long"][:] if "solver/flow_pc_long" in h5 else None}
        mech = None
        if "mech_rebuild" in a:          # a run with the kept mechanics preconditioner
            mech = {"rebuild": bool(a["mech_rebuild"]), "ref_its": float(a["mech_ref_its"]),
                    "pc_setups": int(a["mech_pc_setups_total"]), "has_pc": bool(a["mech_has_pc"])}
    if memory is not None:
        names = [k for k, has in (("flow_last_full", memory["has_last_full"]),
                                  ("flow_pc_matrix", memory["has_pc"])) if has]
        memory.update(read_blocks(path, "solver", {k: lat.pore_ranges for k in names}))
    if mech is not None and mech["has_pc"]:
        mech.update(read_blocks(path, "solver", {"mech_pc_matrix": lat.node_ranges}))
    return {"series": series, "wall_time": wall, "flow_memory": memory, "mech_memory": mech, "flags": flags}


def restore_mech_memory(mech, lat, stored: dict | None) -> None:
    """Give the mechanics solver the memory a checkpoint stored: the matrix its kept
    preconditioner was built from, and its rebuild policy.  A checkpoint without it (none kept, or
    written before the preconditioner was kept) leaves the solver to build one at its next solve."""
    if mech is None or stored is None:
        return
    values = None
    if stored["has_pc"]:
        block = stored["mech_pc_matrix"]
        block = block.reshape(lat.node_shape + (lat.dim, -1))
        mech.network.pattern.fill([block[..., k] for k in range(block.shape[-1])])
        values = mech.network.pattern.values.copy()
    mech.restore_memory({"pc_values": values, "rebuild": stored["rebuild"], "ref_its": stored["ref_its"],
                         "pc_setups": stored["pc_setups"]})


def restore_flow_memory(flow, lat, stored: dict | None) -> None:
    """Give the pressure solver the memory a checkpoint stored (see :func:`_solver_blocks`)."""
    if stored is None:
        return
    last_full = None
    if stored["has_last_full"]:
        vec = lat.pore_vec(stored["flow_last_full"])
        last_full = lat.padded(lat.da_pore, vec) > 0.5
        vec.destroy()
    pc_matrix = None
    if stored["has_pc"]:
        slots = stored["flow_pc_matrix"]
        long_values = stored["long"] if flow.system.rep_local is not None else ()
        flow.pattern.fill([slots[..., k].ravel() for k in range(slots.shape[-1])], long_values=long_values)
        pc_matrix = flow.pattern.values.copy()
    flow.restore_memory({"pc_matrix": pc_matrix, "rebuild": stored["rebuild"], "ref_its": stored["ref_its"],
                         "rebuild_tight": stored["rebuild_tight"],
                         "last_full": last_full, "pc_setups": stored["pc_setups"]})
