"""What the scripts of scripts/ share: how they start the project's Python (the CLI or a worker
under ``mpirun``), their progress log, sweeps, reading run files, JSON measurements and markdown
tables.

Imported as ``_common`` by a script run as ``python scripts/NAME.py`` (its folder is then the first
entry of ``sys.path``); importing it puts the repository root on ``sys.path`` too, so that the
scripts import ``hmpnm_petsc`` from this checkout.  Nothing here imports PETSc or MPI: a driver that
initialised MPI would break the ``mpirun`` children it starts.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: The loose pressure solves of the batched step (docs/model.md section 3, "Inexact active set"),
#: read from runs/large_1024.toml so that the scripts' batched runs and the large batch job agree.
with open(os.path.join(ROOT, "runs", "large_1024.toml"), "rb") as _fh:
    BATCHED_SOLVER = tuple(f"solver.{key}={value:g}" for key, value in tomllib.load(_fh)["solver"].items()
                           if key.startswith("flow_inexact_"))


def set_args(overrides) -> list[str]:
    """``--set KEY=VALUE`` for each override, as the CLI takes them."""
    return [a for s in overrides for a in ("--set", s)]
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

# The project's venv (Makefile: Debian's packages plus the project) when there is one, else this Python.
PYTHON = (os.path.join(ROOT, ".venv", "bin", "python") if os.path.exists(os.path.join(ROOT, ".venv", "bin", "python"))
          else sys.executable)
# Root in a container, and more ranks than cores on a small machine: both refused by default.
MPIRUN = ("mpirun", "--allow-run-as-root", "--oversubscribe")


def log(msg: str) -> None:
    """Print a progress line with the time of day, at once (a driver's output is often a file)."""
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ------------------------------------------------------------------------------ starting processes
def child_env() -> dict:
    """The environment of a child process: this one's without the ``OMPI_*``/``PMIX_*`` variables
    (a driver started under mpirun would otherwise make its own ``mpirun`` join the outer job
    instead of starting one), with the repository root first on ``PYTHONPATH`` (workers import this
    checkout's ``hmpnm_petsc`` wherever they are started from) and ``PYTHONUNBUFFERED`` (their output
    arrives as it is written, also in a log file)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OMPI_", "PMIX_"))}
    env["PYTHONPATH"] = os.pathsep.join([ROOT] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env["PYTHONUNBUFFERED"] = "1"
    return env


def python_cmd(*args: str) -> list[str]:
    """``PYTHON ARGS...``: one serial process (e.g. a script's worker mode)."""
    return [PYTHON, *map(str, args)]


def mpirun_cmd(ranks: int, *args: str) -> list[str]:
    """``mpirun -n RANKS PYTHON ARGS...``: a script or module on ``ranks`` MPI ranks."""
    return [*MPIRUN, "-n", str(ranks), *python_cmd(*args)]


def cli_cmd(ranks: int, *args: str) -> list[str]:
    """``hmpnm ARGS...`` (``python -m hmpnm_petsc.cli``) on ``ranks`` MPI ranks."""
    return mpirun_cmd(ranks, "-m", "hmpnm_petsc.cli", *args)


def run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd)`` from the repository root with :func:`child_env`; ``kwargs`` go to
    ``subprocess.run`` (``capture_output``, ``stdout``, ``text``, ...)."""
    kwargs.setdefault("cwd", ROOT)
    kwargs.setdefault("env", child_env())
    return subprocess.run(cmd, **kwargs)


def run_sweep(sweep_file: str, output: str, ranks: int, **kwargs) -> subprocess.CompletedProcess:
    """``hmpnm sweep SWEEP_FILE --output OUTPUT`` on ``ranks`` ranks (the sweep runs its cases side
    by side on them and continues a sweep that stopped).  Exit codes: 0 all cases finished, 3 some
    case failed (its row says how), others: the sweep itself stopped.  Logs the command first."""
    cmd = cli_cmd(ranks, "sweep", sweep_file, "--output", output)
    log(" ".join(cmd[len(MPIRUN):]))
    return run(cmd, **kwargs)


def sweep_rows(output: str) -> list[dict]:
    """The rows of a sweep's ``summary.csv`` (``hmpnm_petsc.jobs.sweep_store.read_summary``): one
    dict of strings per case, column name to value."""
    from hmpnm_petsc.jobs.sweep_store import read_summary
    return read_summary(os.path.join(output, "summary.csv"))[1]


# ------------------------------------------------------------------------------ reading run files
def read_run(directory: str, series: bool = True, fields: tuple[str, ...] = ()) -> dict:
    """A run's ``DIR/run.h5`` (docs/file-format.md), opened without a lock so that a run still
    writing it can be read.  Keys: ``attrs`` (the file's attributes), ``config`` (the resolved
    configuration: ``tomllib`` of the ``config`` attribute), ``series`` ({name: array}, one row per
    step, SI units) when ``series``, and one {name: array} per field group named in ``fields``
    (e.g. ``"final"``, ``"initial"``).  OSError or KeyError when the file or a group is missing."""
    import h5py
    with h5py.File(os.path.join(directory, "run.h5"), "r", locking=False) as h5:
        out = {"attrs": dict(h5.attrs)}
        text = out["attrs"]["config"]
        out["config"] = tomllib.loads(text.decode("utf-8") if isinstance(text, bytes) else text)
        if series:
            out["series"] = {k: h5["series"][k][:] for k in h5["series"]}
        for group in fields:
            out[group] = {k: h5["fields"][group][k][:] for k in h5["fields"][group]}
    return out


def late_mean_p_in(series: dict) -> float:
    """Mean inlet pressure P_in [Pa] over the second half of the injection: the rows whose time is
    past half the last row's (an unweighted mean of those rows).

    The one meaning for every caller.  The scripts compare it between runs of the same network that
    take different steps (soft against stiff or rigid grains, 2D against 3D): at a constant rate q
    the injected volume is q t, so a window in time is the same part of the injection in each run,
    whereas the second half of the rows (the other definition these scripts had) is not -- an
    event step's time step varies along a run and between runs.  tests/test_trends.py checks the
    trends with this definition, and the paper's figures are drawn against the injected volume."""
    p, t = series["p_in"], series["time"]
    return float(p[t > 0.5 * t[-1]].mean())


# ------------------------------------------------------------------------------ measurements
def save_json(path: str, data) -> None:
    """Write measurements to ``path`` (a temporary file renamed into place, so that a run stopped
    while writing leaves the previous file whole)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path + ".tmp", "w") as fh:
        json.dump(data, fh, indent=1)
        fh.write("\n")
    os.replace(path + ".tmp", path)


def load_json(path: str):
    with open(path) as fh:
        return json.load(fh)


# ------------------------------------------------------------------------------ documents
def markdown_table(header, rows) -> list[str]:
    """Lines of a markdown table: the header row, its ``|---|`` separator and one line per row.
    A cell is written with ``str`` between single spaces; ``None`` is an empty cell (``| |``).
    A row may have fewer cells than the header (e.g. ``N | failed``)."""
    def line(cells):
        return "|" + "|".join(" " if c is None else f" {c} " for c in cells) + "|"
    header = list(header)
    return [line(header), "|" + "---|" * len(header), *(line(r) for r in rows)]


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only: the scripts run without a display)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def write_doc(path: str, lines: list[str], quiet: bool = False) -> None:
    """Write a document's lines (one newline at the end) and say so (unless ``quiet``)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    if not quiet:
        log(f"wrote {path}")
