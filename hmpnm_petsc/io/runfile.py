"""Reading a run file: ``DIR/run.h5`` found, opened and checked, and its summary
(docs/file-format.md).

Serial and free of PETSc, MPI and matplotlib: h5py and numpy only, so ``hmpnm info``, the sweep
store and scripts that call :func:`summary` work anywhere the file can be read.
"""
from __future__ import annotations

import os
import tomllib

import numpy as np

from ..core.errors import InputError

FORMAT_VERSIONS = (1, 2, 3)    # the run.h5 layouts this module reads (3 = hmpnm_petsc.core.config.FORMAT_VERSION;
                               # 1 lacks /mesh and 2 the /xdmf views, which nothing here reads)


class RunFileError(InputError, ValueError):
    """The run directory or file is missing, unreadable, of another format or lacks a group."""


# ------------------------------------------------------------------------------------- reading
def run_file(path) -> str:
    """``DIR/run.h5`` for a run directory, or ``path`` itself when it is a file."""
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, "run.h5")
    if not os.path.exists(path):
        if os.path.basename(path) == "run.h5" and os.path.isdir(os.path.dirname(path) or "."):
            raise RunFileError(f"no run file at {path}")
        raise RunFileError(f"no such run directory or file: {path}")
    if not os.path.isfile(path):
        raise RunFileError(f"not a file: {path}")
    return path


def _open(path):
    import h5py
    try:
        h5 = h5py.File(path, "r", locking=False)     # readable while a job writes it
    except OSError as exc:
        raise RunFileError(f"{path}: not a readable HDF5 file ({exc})") from None
    version = h5.attrs.get("format_version")
    if version is None or int(version) not in FORMAT_VERSIONS or "series" not in h5 or "config" not in h5.attrs:
        h5.close()
        raise RunFileError(f"{path}: not an hmpnm run file of format version {' or '.join(map(str, FORMAT_VERSIONS))} "
                           f"(format_version = {version})")
    return h5


def _config(h5) -> dict:
    text = h5.attrs["config"]
    if isinstance(text, bytes):
        text = text.decode("utf-8")
    return tomllib.loads(text)


def snapshot_groups(h5) -> list[str]:
    """Field groups with a full snapshot: ``step_<k>`` in step order, then ``final`` if present."""
    names = list(h5["fields"]) if "fields" in h5 else []
    steps = sorted((n for n in names if n.startswith("step_") and n[5:].isdigit()), key=lambda n: int(n[5:]))
    return steps + (["final"] if "final" in names else [])


def _last(series, name):
    return float(series[name][-1]) if len(series[name]) else None


def _max(series, name):
    return float(np.max(series[name][:])) if len(series[name]) else None


def summary(path) -> dict:
    """Summary of the run in ``path`` (a run directory or its ``run.h5``).

    Keys (SI units; ``None`` where a run has no completed step):
      ``steps`` completed steps; ``percolated`` bool; ``time`` time of the last row [s] (the
      percolation time when ``percolated``); ``percolation_time`` the same, or None if not
      percolated; ``saturation`` last row of ``series/saturation`` (at percolation when percolated);
      ``injected_volume`` q * time [m^3]; ``p_in_final``, ``p_in_max`` [Pa]; ``max_displacement``
      max of ``series/max_displacement`` [m]; ``max_contraction`` max of ``series/max_contraction``
      [m] (None for format version 1); ``max_aperture_change`` max of
      ``series/max_aperture_change`` [m]; ``max_open_contacts`` max of ``series/n_open_contacts``;
      ``wall_time`` last row of ``series/wall_time`` [s]; ``peak_memory`` [bytes, all ranks] or
      None; ``fractal_dimension`` and ``fractal_dimension_mass_radius`` of the full pores of the
      final field (box counting and mass against radius, hmpnm_petsc.physics.patterns; None below N = 64 or
      without a final field); ``n_ranks``; ``n`` pores per side; ``dim`` 2 or 3;
      ``config`` the resolved configuration as a dict (``tomllib.loads`` of the ``config`` attribute);
      ``path`` the file read.
    """
    path = run_file(path)
    with _open(path) as h5:
        cfg = _config(h5)
        s = h5["series"]
        steps = len(s["step"])
        percolated = bool(h5.attrs["percolated"])
        t = _last(s, "time")
        q = float(cfg["injection"]["rate"])
        opened = s["n_open_contacts"][:]
        from ..physics.patterns import box_counting_dimension, invaded, mass_radius_dimension
        pattern = invaded(h5["fields/final/saturation"][:]) if "fields/final/saturation" in h5 else None
        return {
            "steps": steps,
            "percolated": percolated,
            "time": t,
            "percolation_time": t if percolated else None,
            "saturation": _last(s, "saturation"),
            "injected_volume": None if t is None else q * t,
            "p_in_final": _last(s, "p_in"),
            "p_in_max": _max(s, "p_in"),
            "max_displacement": _max(s, "max_displacement"),
            "max_contraction": _max(s, "max_contraction") if "max_contraction" in s else None,
            "max_aperture_change": _max(s, "max_aperture_change"),
            "max_open_contacts": int(opened.max()) if len(opened) else None,
            "wall_time": _last(s, "wall_time"),
            "peak_memory": int(h5.attrs["peak_memory"]) if "peak_memory" in h5.attrs else None,
            "fractal_dimension": None if pattern is None else box_counting_dimension(pattern),
            "fractal_dimension_mass_radius": None if pattern is None else mass_radius_dimension(pattern),
            "n_ranks": int(h5.attrs["n_ranks"]),
            "n": int(cfg["lattice"]["n"]),
            "dim": int(cfg["lattice"].get("dim", 2)),
            "config": cfg,
            "path": path,
        }


def _num(value, fmt):
    return "-" if value is None else format(value, fmt)


def format_summary(s: dict) -> str:
    """The table ``hmpnm info`` prints, from a :func:`summary` dict."""
    cfg = s["config"]
    lat, fl, mech = cfg["lattice"], cfg["fluids"], cfg["mechanics"]
    if s["percolated"]:
        ptime = _num(s["time"], ".6g")
    else:
        ptime = f"- (not percolated; last row at {_num(s['time'], '.6g')} s)"
    rows = [
        ("run file", s["path"]),
        ("N", f"{' x '.join([str(s['n'])] * s.get('dim', 2))} pores, a = {lat['grain_radius']:.6g} m"),
        ("mechanics", "on" if mech["enabled"] else "off (rigid lattice)"),
        ("E* [Pa]", f"{mech['modulus']:.6g}"),
        ("mu_in [Pa s]", f"{fl['mu_in']:.6g}"),
        ("mu_def [Pa s]", f"{fl['mu_def']:.6g}"),
        ("ift [N/m]", f"{fl['ift']:.6g}"),
        ("q [m^3/s]", f"{cfg['injection']['rate']:.6g}"),
        ("steps", s["steps"]),
        ("percolated", "yes" if s["percolated"] else "no"),
        ("percolation time [s]", ptime),
        ("injected volume [m^3]", _num(s["injected_volume"], ".6g")),
        ("saturation at " + ("percolation" if s["percolated"] else "end"), _num(s["saturation"], ".4f")),
        ("final P_in [Pa]", _num(s["p_in_final"], ".6g")),
        ("max P_in [Pa]", _num(s["p_in_max"], ".6g")),
        ("max displacement [m]", _num(s["max_displacement"], ".4g")),
        ("max contraction [m]", _num(s["max_contraction"], ".4g")),
        ("max aperture change [m]", _num(s["max_aperture_change"], ".4g")),
        ("max open contacts", _num(s["max_open_contacts"], "d")),
        ("fractal dimension (box, mass-radius)", f"{_num(s['fractal_dimension'], '.3f')}, "
                                                 f"{_num(s['fractal_dimension_mass_radius'], '.3f')}"),
        ("peak memory [MiB, all ranks]", _num(None if s["peak_memory"] is None else s["peak_memory"] / 2**20, ".0f")),
        ("wall time [s]", _num(s["wall_time"], ".2f")),
        ("ranks", s["n_ranks"]),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


# ------------------------------------------------------------------------------- pure helpers
