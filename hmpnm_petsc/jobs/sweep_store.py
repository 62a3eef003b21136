"""The sweep directory: ``DIR/cases/<case>/`` with each case's ``status.json``, the claims that
keep two groups off one case, and ``DIR/summary.csv`` rebuilt from the case directories."""
from __future__ import annotations

import csv
import io
import json
import math
import os
import socket

from .sweep_file import Case, Sweep

SUMMARY_COLUMNS = ("steps", "percolated", "percolation_time", "saturation_at_percolation", "final_p_in",
                   "max_p_in", "max_displacement", "max_aperture_change", "max_open_contacts",
                   "fractal_dimension", "wall_time")
STATUSES = ("finished", "failed", "stopped", "pending")


def case_dir(out: str, case: Case) -> str:
    path = os.path.join(out, "cases", case.name)
    if case.former is not None and not os.path.exists(path):
        before = os.path.join(out, "cases", case.former)
        if os.path.exists(before):
            return before                  # a sweep begun before case names were shortened goes on there
    return path


def read_status(out: str, case: Case) -> dict:
    path = os.path.join(case_dir(out, case), "status.json")
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return {"status": "pending"}


def _replace(path: str, text: str) -> bool:
    """Write ``path`` atomically; on a failure (a full disk) the file stays as it was: False."""
    try:
        with open(path + ".tmp", "w") as fh:
            fh.write(text)
        os.replace(path + ".tmp", path)
        return True
    except OSError:
        try:
            os.remove(path + ".tmp")
        except OSError:
            pass
        return False


def write_status(out: str, case: Case, status: dict) -> bool:
    """The case's ``status.json``; False when it could not be written (it then keeps its last one)."""
    path = os.path.join(case_dir(out, case), "status.json")
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
    except OSError:
        return False
    return _replace(path, json.dumps(status))


def write_failed(out: str, case: Case) -> bool:
    """Whether the case ended because its output could not be written (exit code 5): not a result of
    the case, so a sweep run again takes it up again, from its checkpoint if it has one."""
    from ..core.errors import EXIT_WRITE
    status = read_status(out, case)
    return status.get("status") == "failed" and status.get("exit") == EXIT_WRITE


def has_checkpoint(out: str, case: Case) -> bool:
    import glob
    # A checkpoint counts only with its digest (a kill can fall between the two).
    return any(os.path.exists(p + ".sha256")
               for p in glob.glob(os.path.join(case_dir(out, case), "checkpoints", "ckpt_*.h5")))


def case_state(out: str, case: Case, running_as: str | None = None) -> str:
    """finished | failed | stopped | pending.  A case without a final status (being run, or killed
    mid-run) is stopped when it has a checkpoint to continue from, else pending; with
    ``running_as``, a case marked as running reports that instead (the summary says pending)."""
    status = read_status(out, case).get("status", "pending")
    if status in ("finished", "failed", "stopped"):
        return status
    if status == "running" and running_as is not None:
        return running_as
    return "stopped" if has_checkpoint(out, case) else "pending"


class Claim:
    """A group's hold on one case: an exclusive lock on ``DIR/.claims/<case>`` (not on the case's
    own lock file, which the job takes; POSIX record locks are per process)."""

    def __init__(self, out: str, case: Case):
        self.path = os.path.join(out, ".claims", os.path.basename(case_dir(out, case)))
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
    from ..io.runfile import summary
    rows = []
    for case in sweep.cases:
        directory = case_dir(out, case)
        row = {"case": os.path.basename(directory), "directory": os.path.relpath(directory, out)}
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


def write_summary(out: str, sweep: Sweep) -> bool:
    """``DIR/summary.csv``, rebuilt from the case directories and replaced atomically (False, and
    the last one kept, when it cannot be written); a lock on ``DIR/.summary.lock`` keeps two groups
    from writing it at once."""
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
        return _replace(os.path.join(out, "summary.csv"), buf.getvalue())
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
