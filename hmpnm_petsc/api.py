"""The Python API (docs/api.md): run a case in-process, and read runs and sweeps without MPI.

    import hmpnm_petsc as hp
    run = hp.run("runs/reference.toml", output="out/ref", lattice_n=64)
    run.series["p_in"], run.field("saturation"), run.snapshots
    ref = hp.open_run("out/ref")                 # no MPI or PETSc needed
    for case in hp.open_sweep("out/sweep").cases: ...

:func:`run` is ``hmpnm run`` in the calling process: the same files, the same numbers bit for bit,
the same messages (rank 0 prints them, or they go to ``log``); where the CLI would exit with code 2,
3 or 5 it raises the project's exception (InputError, SolverError, WriteError) with the message the
CLI prints, after the same clean-up (the last good state checkpointed, the directory's lock
released, every solver freed).  A run stopped by a signal or the wall-time limit (exit code 4)
returns, with ``stopped`` True.  PETSc options come from ``petsc4py.init`` before the first call, as
for any petsc4py program.
"""
from __future__ import annotations

import csv
import os

import numpy as np


def _overrides(overrides: dict) -> list[str]:
    """``section_key=value`` keywords (``lattice_n=64``; the section is the part before the first
    underscore) and a ``set`` dict of dotted keys -> ``--set`` items."""
    from .core.config import _toml_value
    items = dict(overrides.pop("set", None) or {})
    for name, value in overrides.items():
        section, sep, key = name.partition("_")
        if not sep:
            from .core.errors import ConfigError
            raise ConfigError(f"override {name!r}: write section_key=value (lattice_n=64) or set={{'lattice.n': 64}}")
        items[f"{section}.{key}"] = value
    return [f"{k}={_toml_value(v)}" for k, v in items.items()]


def run(config, output: str = "output", comm=None, restart: str | None = None, overwrite: bool = False,
        walltime: str = "", log: str | None = None, **overrides) -> "Run":
    """Run ``config`` (a TOML run file; None with ``restart``) into ``output`` on ``comm`` (an mpi4py
    communicator; COMM_WORLD by default), collectively.  ``overrides``: ``lattice_n=64`` or
    ``set={"mechanics.shear_ratio": 1.0}``, as ``--set``.  Returns the finished (or stopped) run as
    :class:`Run`; raises InputError, SolverError or WriteError where ``hmpnm run`` exits 2, 3 or 5."""
    import petsc4py
    petsc4py.init()                                # a no-op once PETSc is up
    from mpi4py import MPI
    from .core.errors import EXIT_OK, EXIT_STOPPED, InputError
    from .jobs import job
    comm = MPI.COMM_WORLD if comm is None else comm
    request = job.Request(config=None if config is None else os.fspath(config), overrides=_overrides(dict(overrides)),
                          output=os.fspath(output) if restart is None or output != "output" else None,
                          restart=None if restart is None else os.fspath(restart), walltime=walltime,
                          overwrite=overwrite)
    console = job.Console(comm, log=log)
    code = job.run(request, comm, console=console)
    if code not in (EXIT_OK, EXIT_STOPPED):
        raise console.last_exception if console.last_exception is not None else InputError(console.last_error)
    directory = request.output or (restart if os.path.isdir(restart) else job.run_dir_of(restart))
    result = open_run(directory)
    result.stopped = code == EXIT_STOPPED
    return result


class Run:
    """A run directory read with h5py alone (no MPI, no PETSc).

    ``config``: the run's resolved :class:`~hmpnm_petsc.core.config.Config`; ``series``: a dict of
    numpy arrays, one entry per completed step (docs/file-format.md, "Series"); ``snapshots``: the
    field groups in step order (``"initial"``, ``"step_<k>"``, ``"final"``), and ``steps`` their
    steps (0 for ``initial``, the last step for ``final``); ``summary``: ``hmpnm info``'s numbers.
    """

    def __init__(self, directory: str):
        import h5py
        from .core.config import Config
        from .io.runfile import _open, run_file, snapshot_groups, summary
        self.directory = os.fspath(directory)
        self.path = run_file(self.directory)
        with _open(self.path) as h5:
            text = h5.attrs["config"]
            self.config = Config.from_toml(text.decode() if isinstance(text, bytes) else text)
            self.series = {k: h5["series"][k][:] for k in h5["series"]}
            groups = snapshot_groups(h5)
            self.snapshots = (["initial"] if "fields/initial" in h5 else []) + groups
        last = int(self.series["step"][-1]) if len(self.series["step"]) else 0
        self.steps = [0 if g == "initial" else last if g == "final" else int(g[5:]) for g in self.snapshots]
        self.summary = summary(self.path)
        self.stopped = False
        self._h5py = h5py

    def frame(self):
        """The series as a pandas DataFrame (pandas must be installed)."""
        import pandas
        return pandas.DataFrame(self.series)

    def field(self, name: str, step: int | str | None = None) -> np.ndarray:
        """Field ``name`` (``saturation``, ``pressure``, ``displacement``, ``aperture_x``, ...;
        docs/file-format.md) in natural order, ``[j, i]`` (``[k, j, i]`` in 3D), at ``step``: a
        step with a snapshot, ``"final"`` or ``"initial"`` (default: the last snapshot)."""
        if step is None:
            group = self.snapshots[-1]
        elif isinstance(step, str):
            group = step
        else:
            group = "final" if step == self.steps[-1] and self.snapshots[-1] == "final" else f"step_{int(step)}"
        if group not in self.snapshots:
            from .io.runfile import RunFileError
            raise RunFileError(f"{self.path} has no snapshot at {step!r}: it has {', '.join(self.snapshots)}")
        with self._h5py.File(self.path, "r", locking=False) as h5:
            fields = h5[f"fields/{group}"]
            if name not in fields:
                from .io.runfile import RunFileError
                raise RunFileError(f"{self.path}: snapshot {group} has no field {name!r} (it has {', '.join(fields)})")
            return fields[name][()]

    def __repr__(self) -> str:
        return f"Run({self.directory!r}: {len(self.series['step'])} steps, snapshots {self.snapshots})"


def open_run(directory) -> Run:
    """The run in ``directory`` (or its run.h5)."""
    return Run(directory)


class Sweep:
    """A sweep directory: ``rows`` (summary.csv as dicts, numbers as floats), ``cases`` (a Run for
    each case that has a run.h5, in the sweep's order), ``directory``."""

    def __init__(self, directory: str):
        from .io.runfile import RunFileError
        self.directory = os.fspath(directory)
        path = os.path.join(self.directory, "summary.csv")
        if not os.path.isfile(path):
            raise RunFileError(f"{self.directory} is not a sweep directory (no summary.csv)")
        with open(path, newline="") as fh:
            self.rows = [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(fh)]

    @property
    def cases(self) -> list[Run]:
        out = []
        for row in self.rows:
            where = os.path.join(self.directory, row["directory"])
            if os.path.exists(os.path.join(where, "run.h5")):
                out.append(Run(where))
        return out


def _number(text: str):
    if text in ("", None):
        return None
    if text in ("True", "False"):
        return text == "True"
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return text


def open_sweep(directory) -> Sweep:
    """The sweep in ``directory``."""
    return Sweep(directory)
