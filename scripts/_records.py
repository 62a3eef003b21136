"""Compact records of long runs, committed beside the documents they feed (docs/records/NAME/), so
that a document is regenerated from a clean checkout once the run directory is gone.

A record is a folder of plain files that any tool reads:

- ``config.toml``: the run's resolved configuration (the ``config`` attribute of its run.h5);
  ``hmpnm run config.toml`` repeats the run.
- ``series.csv``: every series of run.h5 (docs/file-format.md), one row per step, SI units, the
  integers as integers and the floats to 12 significant digits (the documents print 6 at most).
- ``fields.npz``: the initial and final fields that the documents draw (``initial/NAME``,
  ``final/NAME`` for NAME in :data:`FIELDS`), at single precision, compressed (numpy's
  ``savez_compressed``; ``numpy.load`` reads it).
- ``record.json``: the file's other attributes (``percolated``, ``peak_memory``, ``n_ranks``,
  ``format_version``), the sizes [bytes] of run.h5 and of the whole run directory, the run's
  parts as a batch job ran it (how each started and ended, from its log), and which series are
  integers.

:func:`read_record` gives the same dictionary as reading the run directory (``_common.read_run``
with the fields, plus ``bytes``, ``run_h5`` and ``parts``), so a document's code takes either.
"""
from __future__ import annotations

import csv
import io
import json
import os
import time
import tomllib

import numpy as np

from _common import read_run, save_json
from hmpnm_petsc.io.text_file import replace_text

FIELDS = ("saturation", "pressure", "displacement", "aperture_x", "aperture_y")   #: kept per snapshot
GROUPS = ("initial", "final")


def _plain(value):
    """An HDF5 attribute as JSON: numpy scalars to Python numbers, bytes to text."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_record(run: dict, record: str, source: str) -> None:
    """Write ``run`` (a dictionary as :func:`read_record` returns it: ``_common.read_run`` of a run
    directory with the fields of :data:`GROUPS`, plus ``bytes``, ``run_h5`` and ``parts``) into the
    folder ``record``; ``source`` names where it came from.  Each file is written whole or not at
    all (a temporary file renamed into place)."""
    os.makedirs(record, exist_ok=True)
    text = run["attrs"]["config"]
    replace_text(os.path.join(record, "config.toml"), text.decode("utf-8") if isinstance(text, bytes) else text)
    series = run["series"]
    names = sorted(series)
    columns = [np.asarray(series[k]) for k in names]
    kinds = [bool(np.issubdtype(c.dtype, np.integer) or c.dtype == bool) for c in columns]
    table = io.StringIO()
    out = csv.writer(table, lineterminator="\n")
    out.writerow(names)
    for i in range(len(columns[0])):
        out.writerow([int(c[i]) if k else f"{float(c[i]):.12g}" for c, k in zip(columns, kinds)])
    replace_text(os.path.join(record, "series.csv"), table.getvalue())
    arrays = {f"{g}/{k}": np.asarray(run[g][k], dtype=np.float32) for g in GROUPS for k in FIELDS if k in run[g]}
    fields = os.path.join(record, "fields.npz")
    with open(fields + ".tmp", "wb") as fh:
        np.savez_compressed(fh, **arrays)
    os.replace(fields + ".tmp", fields)
    save_json(os.path.join(record, "record.json"), {
        "attrs": {k: _plain(v) for k, v in run["attrs"].items() if k != "config"},
        "bytes": int(run["bytes"]), "run_h5": int(run["run_h5"]),
        "parts": [list(p) for p in run.get("parts", [])], "source": source,
        "integer_series": [k for k, integer in zip(names, kinds) if integer],
        "recorded": time.strftime("%Y-%m-%d")})


def read_record(record: str) -> dict:
    """A record folder as the dictionary of :func:`write_record` (fields as float64 arrays);
    OSError when a file is missing."""
    with open(os.path.join(record, "record.json")) as fh:
        meta = json.load(fh)
    with open(os.path.join(record, "config.toml")) as fh:
        text = fh.read()
    with open(os.path.join(record, "series.csv"), newline="") as fh:
        table = list(csv.reader(fh))
    names, body = table[0], table[1:]
    integer = set(meta["integer_series"])
    series = {name: np.array([row[j] for row in body], dtype=np.int64 if name in integer else float)
              for j, name in enumerate(names)}
    out = {"attrs": {**meta["attrs"], "config": text}, "config": tomllib.loads(text), "series": series,
           "bytes": meta["bytes"], "run_h5": meta["run_h5"], "parts": [tuple(p) for p in meta["parts"]],
           "record": record}
    with np.load(os.path.join(record, "fields.npz")) as npz:
        for g in GROUPS:
            out[g] = {key.split("/", 1)[1]: npz[key].astype(float) for key in npz.files if key.startswith(g + "/")}
    return out


def run_with_sizes(directory: str, parts=()) -> dict:
    """A run directory as :func:`read_record` gives a record: its series, initial and final fields,
    attributes and configuration, the sizes [bytes] of its run.h5 and of the whole directory
    (checkpoints included), and ``parts``."""
    out = read_run(directory, fields=GROUPS)
    size = sum(os.path.getsize(os.path.join(dp, name)) for dp, _, names in os.walk(directory) for name in names)
    return {**out, "bytes": size, "run_h5": os.path.getsize(os.path.join(directory, "run.h5")), "parts": list(parts)}
