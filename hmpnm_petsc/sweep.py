"""``hmpnm sweep SWEEP.toml --output DIR``: a study of many cases in one ``mpirun``.

The sweep file (TOML)::

    base = "../runs/reference.toml"      # the case every run starts from, relative to this file
                                         # (or a list of run files: the cases then vary over them)
    ranks_per_case = 1                   # k: COMM_WORLD is split into P / k groups of k ranks
    seeds = [1, 2, 3]                    # shorthand for a varied lattice.seed
    zip = false                          # true: pair the [vary] lists instead of their product
    [set]                                # overrides of every case
    "lattice.n" = 64
    [vary]                               # lists, one value per case (product, or zipped)
    "fluids.mu_in" = [1e-4, 1e-3, 1e-2]

Each group of k ranks takes the next case that is neither finished nor failed nor held by another
group (largest lattice first; the claim is an ``fcntl`` lock on ``DIR/.claims/<case>``, so groups
need no coordinator and a killed group's cases are free again), and runs it with job.py exactly as
``hmpnm run`` would on k ranks, in ``DIR/cases/<case>/``: the same run.h5, checkpoints and XDMF, the
same numbers bit for bit.  A case's messages go to its ``run.log``; its outcome to ``status.json``
(finished, failed with the message, or stopped); ``DIR/summary.csv`` is rebuilt from the case
directories after every case.  Calling the same command again continues: finished and failed cases
are kept, stopped ones restart from their checkpoints, pending ones run.  SIGTERM, SIGUSR1 and
``--walltime`` make every group checkpoint its case; the sweep then exits with 4.  Exit codes: 0
all finished, 3 some case failed, 4 stopped before the end, 2 bad input.
"""
from __future__ import annotations

import csv
import io
import itertools
import json
import math
import os
import socket
import time
import tomllib
from dataclasses import dataclass

from .config import Config, ConfigError, _toml_value, parse_walltime

SWEEP_KEYS = ("base", "ranks_per_case", "seeds", "zip", "set", "vary")
SUMMARY_COLUMNS = ("steps", "percolated", "percolation_time", "saturation_at_percolation", "final_p_in",
                   "max_p_in", "max_displacement", "max_aperture_change", "max_open_contacts",
                   "fractal_dimension", "wall_time")
STATUSES = ("finished", "failed", "stopped", "pending")


class SweepError(ConfigError):
    """A sweep file or sweep directory that cannot be used (exit code 2)."""


@dataclass(frozen=True)
class Case:
    index: int
    name: str               #: directory name under DIR/cases
    values: tuple           #: ((dotted key, value), ...) of the varied keys, lattice.seed included
    n: int                  #: number of pores (N^dim), for largest-first order
    base: str               #: the run file it starts from
    stem: str | None = None  #: the run file's name when the sweep varies over several

    @property
    def overrides(self) -> list[str]:
        return [f"{k}={_toml_value(v)}" for k, v in self.values]


@dataclass(frozen=True)
class Sweep:
    bases: tuple            #: absolute paths of the base run files
    ranks_per_case: int
    fixed: tuple            #: ((dotted key, value), ...) of [set]
    varied: tuple           #: the varied dotted keys, in order (lattice.seed last when seeds given)
    cases: tuple
    text: str               #: the sweep file as given (kept in DIR/sweep.toml)

    def overrides(self, case: Case) -> list[str]:
        return [f"{k}={_toml_value(v)}" for k, v in self.fixed] + case.overrides


def _label(value) -> str:
    text = repr(value) if isinstance(value, float) else str(value).lower() if isinstance(value, bool) else str(value)
    return "".join(c if c.isalnum() or c in ".-+" else "-" for c in text)


def load(path: str) -> Sweep:
    """Read and check a sweep file; every case's configuration is validated before anything runs."""
    if not os.path.isfile(path):
        raise SweepError(f"sweep file not found: {path}")
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
        data = tomllib.loads(text)
    except (OSError, UnicodeError) as exc:
        raise SweepError(f"cannot read sweep file {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML: {exc}") from None
    unknown = [k for k in data if k not in SWEEP_KEYS]
    if unknown:
        raise SweepError(f"{path}: unknown key {unknown[0]!r} (known: {', '.join(SWEEP_KEYS)})")
    given = data.get("base")
    bases = [given] if isinstance(given, str) else given
    if not isinstance(bases, list) or not bases or not all(isinstance(b, str) for b in bases):
        raise SweepError(f"{path}: 'base' (the run file every case starts from, or a list of them) must be "
                         f"given as a string or a list of strings")
    bases = [os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(path)), b)) for b in bases]
    for b in bases:
        if not os.path.isfile(b):
            raise SweepError(f"{path}: base run file not found: {b}")
    stems = [os.path.splitext(os.path.basename(b))[0] for b in bases]
    if len(set(stems)) != len(stems):
        raise SweepError(f"{path}: two base run files of one name: {', '.join(stems)}")
    k = data.get("ranks_per_case", 1)
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise SweepError(f"{path}: ranks_per_case must be an integer >= 1, got {k!r}")
    zipped = data.get("zip", False)
    if not isinstance(zipped, bool):
        raise SweepError(f"{path}: zip must be true or false, got {zipped!r}")
    fixed = data.get("set", {})
    vary = data.get("vary", {})
    for name, table in (("set", fixed), ("vary", vary)):
        if not isinstance(table, dict):
            raise SweepError(f"{path}: [{name}] must be a table of \"section.key\" = value")
        for key in table:
            if key.count(".") != 1:
                raise SweepError(f"{path}: [{name}] key {key!r} must be a quoted \"section.key\"")
    for key, values in vary.items():
        if not isinstance(values, list) or not values:
            raise SweepError(f"{path}: [vary] {key!r} must be a non-empty list, got {values!r}")
        if key in fixed:
            raise SweepError(f"{path}: {key!r} is both in [set] and in [vary]")
    seeds = data.get("seeds")
    if seeds is not None:
        if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool)
                                                             for s in seeds):
            raise SweepError(f"{path}: seeds must be a non-empty list of integers, got {seeds!r}")
        if "lattice.seed" in vary or "lattice.seed" in fixed:
            raise SweepError(f"{path}: give the seeds either as 'seeds' or as lattice.seed, not both")
    keys = list(vary)
    if zipped:
        lengths = {len(v) for v in vary.values()}
        if len(lengths) > 1:
            raise SweepError(f"{path}: zip = true needs [vary] lists of one length, got "
                             + ", ".join(f"{k}: {len(v)}" for k, v in vary.items()))
        combos = list(zip(*vary.values())) if vary else [()]
    else:
        combos = list(itertools.product(*vary.values())) if vary else [()]
    if seeds is not None:
        combos = [c + (s,) for c in combos for s in seeds]
        keys.append("lattice.seed")
    fixed_items = tuple(fixed.items())
    cases = []
    index = 0
    for base, stem in zip(bases, stems):
        for combo in combos:
            values = tuple(zip(keys, combo))
            name = f"{index:03d}" + (f"_{stem}" if len(bases) > 1 else "") + \
                "".join(f"_{key.split('.')[1]}={_label(v)}" for key, v in values)
            try:
                overrides = [f"{key}={_toml_value(v)}" for key, v in fixed_items + values]
            except TypeError:
                bad = next(f"{key} = {v!r}" for key, v in fixed_items + values
                           if not isinstance(v, (bool, int, float, str)))
                raise SweepError(f"{path}: {bad} is no number, boolean or string") from None
            cases.append(_case(path, index, name, base, stem if len(bases) > 1 else None, values, overrides))
            index += 1
    varied = (("base",) if len(bases) > 1 else ()) + tuple(keys)
    return Sweep(tuple(bases), k, fixed_items, varied, tuple(cases), text)


def _case(path, index, name, base, stem, values, overrides) -> Case:
    try:
        cfg = Config.load(base, overrides)
    except ConfigError as exc:
        raise SweepError(f"{path}: case {name}: {exc}") from None
    except TypeError as exc:
        raise SweepError(f"{path}: case {name}: a value that is no TOML scalar ({exc})") from None
    return Case(index, name, values, cfg.lattice.n ** cfg.lattice.dim, base, stem)


# ---------------------------------------------------------------- the sweep directory
def case_dir(out: str, case: Case) -> str:
    return os.path.join(out, "cases", case.name)


def read_status(out: str, case: Case) -> dict:
    path = os.path.join(case_dir(out, case), "status.json")
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return {"status": "pending"}


def write_status(out: str, case: Case, status: dict) -> None:
    path = os.path.join(case_dir(out, case), "status.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as fh:
        json.dump(status, fh)
    os.replace(path + ".tmp", path)


def case_state(out: str, case: Case, running_as: str | None = None) -> str:
    """finished | failed | stopped | pending.  A case without a final status (being run, or killed
    mid-run) is stopped when it has a checkpoint to continue from, else pending; with
    ``running_as``, a case marked as running reports that instead (the summary says pending)."""
    status = read_status(out, case).get("status", "pending")
    if status in ("finished", "failed", "stopped"):
        return status
    if status == "running" and running_as is not None:
        return running_as
    import glob
    # A checkpoint counts only with its digest (a kill can fall between the two).
    done = [p for p in glob.glob(os.path.join(case_dir(out, case), "checkpoints", "ckpt_*.h5"))
            if os.path.exists(p + ".sha256")]
    return "stopped" if done else "pending"


class Claim:
    """A group's hold on one case: an exclusive lock on ``DIR/.claims/<case>`` (not on the case's
    own lock file, which the job takes; POSIX record locks are per process)."""

    def __init__(self, out: str, case: Case):
        self.path = os.path.join(out, ".claims", case.name)
        self.fd = None

    def take(self) -> bool:
        """True if this process now holds the case; False if another does.  A file system without
        working locks raises OSError (the sweep checks for that before it starts)."""
        import errno
        import fcntl
        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EACCES, errno.EAGAIN):
                return False
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"host={socket.gethostname()} pid={os.getpid()}\n".encode(), 0)
        self.fd = fd
        return True

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def summary_rows(out: str, sweep: Sweep) -> list[dict]:
    """One row per case: case, directory, the varied keys, status and the run summary."""
    from .plotting import summary
    rows = []
    for case in sweep.cases:
        directory = case_dir(out, case)
        row = {"case": case.name, "directory": os.path.relpath(directory, out)}
        if case.stem is not None:
            row["base"] = case.stem
        row.update({k: v for k, v in case.values})
        row["status"] = case_state(out, case, running_as="pending")
        values = dict.fromkeys(SUMMARY_COLUMNS)
        if os.path.exists(os.path.join(directory, "run.h5")):
            try:
                s = summary(directory)
                values.update(steps=s["steps"], percolated=s["percolated"],
                              percolation_time=s["percolation_time"],
                              saturation_at_percolation=s["saturation"] if s["percolated"] else None,
                              final_p_in=s["p_in_final"], max_p_in=s["p_in_max"],
                              max_displacement=s["max_displacement"], max_aperture_change=s["max_aperture_change"],
                              max_open_contacts=s["max_open_contacts"], fractal_dimension=s["fractal_dimension"],
                              wall_time=s["wall_time"])
            except Exception:               # a file another group is writing: no summary for it yet
                pass
        row.update(values)
        rows.append(row)
    return rows


def write_summary(out: str, sweep: Sweep) -> None:
    """``DIR/summary.csv``, rebuilt from the case directories and replaced atomically; a lock on
    ``DIR/.summary.lock`` keeps two groups from writing it at once."""
    import fcntl
    columns = ["case", "directory", *sweep.varied, "status", *SUMMARY_COLUMNS]
    fd = os.open(os.path.join(out, ".summary.lock"), os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX)
        buf = io.StringIO()
        writer = csv.DictWriter(buf, columns, lineterminator="\n")
        writer.writeheader()
        for row in summary_rows(out, sweep):
            writer.writerow({k: ("" if row.get(k) is None else repr(row[k]) if isinstance(row[k], float)
                                 else row[k]) for k in columns})
        path = os.path.join(out, "summary.csv")
        with open(path + ".tmp", "w") as fh:
            fh.write(buf.getvalue())
        os.replace(path + ".tmp", path)
    finally:
        os.close(fd)


def read_summary(path: str) -> tuple[list[str], list[dict]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def format_sweep(directory: str) -> str:
    """``hmpnm info`` of a sweep: the cases grouped over seeds, mean and standard deviation of every
    numeric column (with the number of finished seeds)."""
    columns, rows = read_summary(os.path.join(directory, "summary.csv"))
    first = columns.index("status")
    varied = [c for c in columns[2:first] if c != "lattice.seed"]
    numeric = ("steps", "percolation_time", "saturation_at_percolation", "final_p_in", "max_p_in",
               "max_displacement", "max_aperture_change", "max_open_contacts", "fractal_dimension", "wall_time")
    groups: dict = {}
    for row in rows:
        groups.setdefault(tuple(row[c] for c in varied), []).append(row)
    counts = {s: sum(r["status"] == s for r in rows) for s in STATUSES}
    lines = [f"sweep {directory}: {len(rows)} cases, " + ", ".join(f"{v} {k}" for k, v in counts.items() if v)]
    head = varied + ["cases", "finished"] + [f"{c} (mean +- std)" for c in numeric]
    table = [head]
    for key, members in groups.items():
        cells = list(key) + [str(len(members)), str(sum(r["status"] == "finished" for r in members))]
        for c in numeric:
            vals = [float(r[c]) for r in members if r.get(c) not in (None, "")]
            if not vals:
                cells.append("-")
            else:
                mean = sum(vals) / len(vals)
                std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
                cells.append(f"{mean:.4g} +- {std:.2g}")
        table.append(cells)
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    lines += ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in table]
    return "\n".join(lines)


# ---------------------------------------------------------------- running
def _prepare(path: str, out: str, walltime: str, world_size: int) -> Sweep:
    """World rank 0: the sweep, checked against the directory (a second call must be the same sweep)."""
    if walltime:
        parse_walltime(walltime)
    sweep = load(path)
    if world_size % sweep.ranks_per_case:
        raise SweepError(f"{world_size} ranks cannot be split into groups of ranks_per_case = "
                         f"{sweep.ranks_per_case}: start the sweep on a multiple of {sweep.ranks_per_case} ranks")
    kept = os.path.join(out, "sweep.toml")
    if os.path.exists(kept):
        with open(kept) as fh:
            if fh.read() != sweep.text:
                raise SweepError(f"{out} holds another sweep ({kept} differs from {path}); choose another "
                                 f"--output or remove {out}")
    else:
        os.makedirs(out, exist_ok=True)
        with open(kept + ".tmp", "w") as fh:
            fh.write(sweep.text)
        os.replace(kept + ".tmp", kept)
    probe = Claim(out, Case(-1, ".probe", (), 0, sweep.bases[0]))
    try:
        probe.take()                      # groups claim cases by file locks: they must work here
    except OSError as exc:
        raise SweepError(f"{out}: the file system has no working file locks ({exc.strerror}); the groups of "
                         f"a sweep claim their cases with them: put the sweep directory elsewhere") from None
    probe.release()
    return sweep


def run(path: str, out: str, walltime: str, comm) -> int:
    """The whole sweep on ``comm`` (mpi4py COMM_WORLD); returns the exit code."""
    from . import job
    from .jobcontrol import Signals
    start = time.perf_counter()
    console = job.Console(comm)
    msg = None
    if comm.Get_rank() == 0:
        try:
            msg = ("ok", _prepare(path, out, walltime, comm.Get_size()))
        except (ConfigError, OSError) as exc:
            msg = ("error", str(exc))
        except Exception as exc:                # whatever it is, every rank must hear of it
            msg = ("error", f"{type(exc).__name__}: {exc}")
    status, payload = comm.bcast(msg, root=0)
    if status != "ok":
        console.error(payload)
        return job.EXIT_INPUT
    sweep = payload
    k = sweep.ranks_per_case
    group = comm.Split(comm.Get_rank() // k, comm.Get_rank())
    ngroups = comm.Get_size() // k
    limit = parse_walltime(walltime)
    Signals.install()
    order = sorted(sweep.cases, key=lambda c: (-c.n, c.index))
    progress = _Progress(comm, out, sweep, ngroups, start)
    progress.say(force=True)
    while True:
        # The group's rank 0 picks the next case; the group follows.
        pick, claim = None, None
        if group.Get_rank() == 0:
            # No new case in the last 5 % of the time: it would only set up, checkpoint and stop.
            late = limit > 0 and time.perf_counter() - start > 0.95 * limit
            if Signals.name is None and not late:
                for case in order:
                    if case_state(out, case) in ("finished", "failed"):
                        continue
                    claim = Claim(out, case)
                    if claim.take():
                        if case_state(out, case) in ("finished", "failed"):   # finished meanwhile
                            claim.release()
                            continue
                        pick = case.index
                        break
                    claim = None
        pick = group.bcast(pick, root=0)
        if pick is None:
            break
        case = sweep.cases[pick]
        directory = case_dir(out, case)
        if group.Get_rank() == 0:
            os.makedirs(directory, exist_ok=True)
            write_status(out, case, {"status": "running", "host": socket.gethostname(), "pid": os.getpid()})
        restartable = group.bcast(case_state(out, case) == "stopped" if group.Get_rank() == 0 else None, root=0)
        req = job.Request(config=None if restartable else case.base,
                          overrides=[] if restartable else sweep.overrides(case), output=directory,
                          restart=directory if restartable else None, walltime=walltime,
                          overwrite=not restartable)     # a pending case's partial output is the sweep's own
        log = job.Console(group, log=os.path.join(directory, "run.log"))
        code = job.run(req, group, console=log, start=start, tick=progress.say)
        if group.Get_rank() == 0:
            outcome = {job.EXIT_OK: "finished", job.EXIT_STOPPED: "stopped"}.get(code, "failed")
            write_status(out, case, {"status": outcome, "exit": code, "message": log.last_error or ""})
            claim.release()
            write_summary(out, sweep)
        if code == job.EXIT_STOPPED:
            break
    group.Free()
    comm.Barrier()
    code = job.EXIT_OK
    if comm.Get_rank() == 0:
        write_summary(out, sweep)
        states = [case_state(out, c) for c in sweep.cases]
        if any(s in ("stopped", "pending") for s in states):
            code = job.EXIT_STOPPED
        elif "failed" in states:
            code = job.EXIT_SOLVER
    code = comm.bcast(code, root=0)
    progress.say(force=True)
    if code == job.EXIT_STOPPED:
        console.say(f"hmpnm: sweep stopped before its end; continue it with the same command "
                    f"(hmpnm sweep {path} --output {out})")
    elif code == job.EXIT_SOLVER:
        console.say(f"hmpnm: sweep ended; some cases failed (their messages are in {out}/summary.csv "
                    f"and their run.log)")
    return code


class _Progress:
    """World rank 0's progress line (cases done / total, running, ETA), every 10 s at step ends."""

    def __init__(self, comm, out, sweep, ngroups, start):
        self.rank = comm.Get_rank()
        self.out, self.sweep, self.ngroups, self.start = out, sweep, ngroups, start
        self.last = 0.0

    def say(self, force: bool = False) -> None:
        if self.rank != 0:
            return
        now = time.perf_counter()
        if not force and now - self.last < 10.0:
            return
        self.last = now
        states = [read_status(self.out, c).get("status", "pending") for c in self.sweep.cases]
        done = sum(s in ("finished", "failed") for s in states)
        running = sum(s == "running" for s in states)
        total = len(states)
        elapsed = now - self.start
        eta = "-"
        if 0 < done < total:
            eta = f"{elapsed / done * (total - done):.0f} s"
        print(f"sweep: {done}/{total} cases done ({sum(s == 'failed' for s in states)} failed), "
              f"{running} running, {elapsed:.0f} s elapsed, ETA {eta}", flush=True)
