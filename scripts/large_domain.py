"""Large domains: coupled reference-physics injections at N = 50 ... 512 to percolation, and
docs/large-domain.md from them.

    /usr/bin/python3 scripts/large_domain.py                 # N = 50 128 256 512 on 2 ranks
    /usr/bin/python3 scripts/large_domain.py --sizes 50 128 --np 2 --work output/large
    /usr/bin/python3 scripts/large_domain.py --doc-only      # redo the document from the runs or their records

Every run is `hmpnm run runs/reference.toml --set lattice.n=N --set run.step_rule=batched` (the
batched step of docs/model.md section 4, the reference physics otherwise), with the loose pressure
solves that suit the batched step (`solver.flow_inexact_rtol = 5e-4`, `solver.flow_inexact_factor =
0.4`, as in runs/large_1024.toml; docs/model.md section 3).  Each record holds the configuration it
ran with.  The largest one is run
as a batch job would be: started with `--walltime` (`--first-part`, default 00:30:00) so that it
stops at least once, then continued with `hmpnm run --restart DIR` until it percolates; the
document reports the parts.  Finished runs in the work folder are reused, and an unfinished one is
continued, so the script itself can be stopped and started again.

Every finished run leaves a record in docs/records/large_nN (_records.py); a size whose run
directory is gone is documented from its record.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

from _common import (BATCHED_SOLVER, MPIRUN, ROOT, cli_cmd, log, markdown_table, pyplot, read_run, run as run_cmd,
                     set_args, write_doc)
from _records import read_record, run_with_sizes, write_record


def percolated(directory) -> bool:
    try:
        return bool(read_run(directory, series=False)["attrs"]["percolated"])
    except (OSError, KeyError):
        return False


def name(n: int, kappa: float = 0.0) -> str:
    """The run's name (work folder ``WORK/NAME``, record ``docs/records/large_NAME``): ``nN``, and
    ``nN_kappaK`` with tangential springs (mechanics.shear_ratio = K)."""
    return f"n{n}" if kappa == 0 else f"n{n}_kappa{kappa:g}"


def run(n: int, np_: int, work: str, first_part: str | None, kappa: float = 0.0) -> dict:
    """Run (or continue) the N x N case to percolation; returns the parts' exit codes and times."""
    directory = os.path.join(work, name(n, kappa))
    parts = []
    case = ["--set", f"lattice.n={n}", "--set", "run.step_rule=batched",
            *set_args(BATCHED_SOLVER), "--set", "output.progress_seconds=60",
            "--set", "checkpoint.every_seconds=600"] + (["--set", f"mechanics.shear_ratio={kappa:g}"] if kappa else [])
    while not percolated(directory):
        started = os.path.isdir(os.path.join(directory, "checkpoints"))
        args = ["--restart", directory] if started else [os.path.join(ROOT, "runs", "reference.toml"),
                                                          "--output", directory, *case]
        if first_part and not parts and not started:
            args += ["--walltime", first_part]
        cmd = cli_cmd(np_, "run", *args)
        log(f"N = {n}: {' '.join(cmd[len(MPIRUN):])}")
        t = time.perf_counter()
        with open(os.path.join(work, f"{name(n, kappa)}.log"), "a") as fh:
            code = run_cmd(cmd, stdout=fh, stderr=subprocess.STDOUT).returncode
        parts.append({"exit": code, "seconds": time.perf_counter() - t})
        log(f"N = {n}: exit {code} after {parts[-1]['seconds']:.0f} s")
        if code not in (0, 4):
            sys.exit(f"N = {n} failed (exit {code}); see {work}/{name(n, kappa)}.log")
    return {"directory": directory, "parts": parts}


# ------------------------------------------------------------------------------------ reading
def load(work: str, n: int, records: str, kappa: float = 0.0) -> dict | None:
    """The N x N run: from the work folder when it percolated there (its record in ``records`` is
    then rewritten from it), else from its committed record (docs/records/large_nN, _records.py),
    else None."""
    directory, record = os.path.join(work, name(n, kappa)), os.path.join(records, f"large_{name(n, kappa)}")
    if percolated(directory):
        run = run_with_sizes(directory, parts_of(os.path.join(work, f"{name(n, kappa)}.log")))
        write_record(run, record, source=f"scripts/large_domain.py, run directory {directory}")
        log(f"N = {n}: from {directory}; record {os.path.relpath(record, ROOT)} written")
        return run
    if os.path.exists(os.path.join(record, "record.json")):
        log(f"N = {n}: from its record {os.path.relpath(record, ROOT)}")
        return read_record(record)
    return None


def parts_of(log_path: str) -> list[tuple[str, str]]:
    """(how it started, how it ended) of every part, from the run's log.  A part that ended without
    a line of its own (killed, e.g. with its session) ends where the next part restarted from."""
    out = []
    if not os.path.exists(log_path):
        return out
    start = end = None
    for line in open(log_path):
        restart = line.startswith("hmpnm: restarted from")
        if restart or (line.startswith("hmpnm: ") and " pores on " in line and start is None):
            new = line.split(" at ")[1].split(",")[0] if restart else "step 0"
            if start is not None:
                out.append((start, end or (f"killed; its steps up to {new} kept by a checkpoint" if new != start
                                           else f"killed before its first checkpoint; redone from {new}")))
            start, end = new, None
        elif line.startswith("hmpnm: stopped by"):
            end = line.split(";")[0][len("hmpnm: "):]
        elif line.startswith("hmpnm: ") and " steps, percolated" in line:
            end = "percolated"
    if start is not None and end is not None:
        out.append((start, end))
    return out


# ------------------------------------------------------------------------------------ figures
A = 1e-3                # grain radius a of runs/reference.toml [m]; the grain spacing l is 2 a


def figures(run: dict, n: int, out: str) -> list[str]:
    """The largest run at percolation: saturation on the deformed lattice, displacement and aperture
    change, and its series; the paths of the three PNGs written into ``out``."""
    from hmpnm_petsc.io import plots as plotting
    disp = run["final"]["displacement"].astype(float)
    mag = plotting.default_magnification(disp, A)
    p = os.path.join(out, f"large_n{n}_saturation.png")
    plotting.plot_saturation(run["final"]["saturation"], disp, A, mag, p,
                             title=f"{n} x {n} at percolation: saturation; grain lattice (every "
                                   f"{max(1, n // 64)}th line), displacement x {mag:g}")
    return [p, _deformation_figure(run, n, disp, out), _series_figure(run, n, out)]


def _deformation_figure(run: dict, n: int, disp, out: str) -> str:
    plt = pyplot()
    f, f0 = run["final"], run["initial"]
    l, mm = 2 * A, 1e3
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), layout="constrained")
    L = n * l * mm
    umag = np.hypot(disp[..., 0], disp[..., 1]) * mm
    im = axes[0].imshow(umag, origin="lower", extent=(0, L, 0, L), cmap="magma")
    fig.colorbar(im, ax=axes[0], label="|u| [mm]")
    axes[0].set_title(f"displacement magnitude (max {umag.max():.2f} mm = {umag.max() / (l * mm):.2f} l)", fontsize=9)
    rel = np.zeros((n, n))
    rel[:, :-1] += (f["aperture_x"] - f0["aperture_x"]) / f0["aperture_x"]
    rel[:-1, :] += (f["aperture_y"] - f0["aperture_y"]) / f0["aperture_y"]
    count = np.full((n, n), 2.0)
    count[:, -1] -= 1
    count[-1, :] -= 1
    rel /= np.maximum(count, 1)
    lim = np.percentile(np.abs(rel), 99.5)
    im = axes[1].imshow(rel * 100, origin="lower", extent=(0, L, 0, L), cmap="RdBu_r", vmin=-lim * 100, vmax=lim * 100)
    fig.colorbar(im, ax=axes[1], label="(r - r0) / r0 [%], mean of a pore's east and north throats")
    axes[1].set_title("aperture change", fontsize=9)
    for ax in axes:
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
    p = os.path.join(out, f"large_n{n}_deformation.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _series_figure(run: dict, n: int, out: str) -> str:
    plt = pyplot()
    s = run["series"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), layout="constrained")
    q = run["config"]["injection"]["rate"]            # [m^3/s]
    axes[0].plot(s["time"] * q * 1e6, s["p_in"], lw=0.6)
    axes[0].set_xlabel("injected volume [cm^3]")
    axes[0].set_ylabel("P_in [Pa]")
    axes[0].set_title("inlet pressure", fontsize=9)
    axes[1].plot(s["time"], s["front_radius"] / A, lw=0.8)
    axes[1].set_xlabel("time [s]")
    axes[1].set_ylabel("front radius [a]")
    axes[1].set_title("front radius (largest distance of a full pore from the centre)", fontsize=9)
    for ax in axes:
        ax.grid(alpha=0.3, lw=0.5)
    p = os.path.join(out, f"large_n{n}_series.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def size_figure(runs: dict, out: str) -> str:
    """Saturation and P_in at percolation, largest displacement and contraction against N."""
    plt = pyplot()
    ns = sorted(runs)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4), layout="constrained")
    sat = [runs[n]["series"]["saturation"][-1] for n in ns]
    pin = [runs[n]["series"]["p_in"][-1] for n in ns]
    umax = [runs[n]["series"]["max_displacement"].max() / 2e-3 for n in ns]
    hmax = [runs[n]["series"]["max_contraction"].max() / 1e-3 for n in ns]
    axes[0].plot(ns, sat, "o-")
    axes[0].set_ylabel("saturation at percolation")
    axes[1].plot(ns, pin, "o-")
    axes[1].set_ylabel("P_in at percolation [Pa]")
    axes[2].plot(ns, umax, "o-", label="largest |u| [l]")
    axes[2].plot(ns, hmax, "s-", label="largest contraction [a]")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("N")
        ax.grid(alpha=0.3, lw=0.5)
    p = os.path.join(out, "large_vs_n.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def plus_index(disp) -> float:
    """How much the displacement follows the two lattice axes through the inlet (the "+" of
    independent chains): mean |u| of the nodes within 2 spacings of either axis over that of the
    other nodes, both at distances N/8 to 3N/8 from the centre.  1 for a radially symmetric field."""
    m = disp.shape[0] - 1                                   # nodes 0..N per axis
    c = np.arange(m + 1) - m / 2.0
    x, y = np.meshgrid(c, c, indexing="xy")
    r = np.hypot(x, y)
    ring = (r >= m / 8) & (r <= 3 * m / 8)
    near = (np.abs(x) <= 2) | (np.abs(y) <= 2)
    u = np.hypot(disp[..., 0], disp[..., 1])
    return float(u[ring & near].mean() / u[ring & ~near].mean())


def shear_figure(runs: dict, n: int, out: str) -> str:
    """|u| at percolation without and with tangential springs (one colour scale), and P_in."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4), layout="constrained")
    l, mm = 2 * A, 1e3
    L = n * l * mm
    mags = {k: np.hypot(r["final"]["displacement"][..., 0], r["final"]["displacement"][..., 1]).astype(float) * mm
            for k, r in runs.items()}
    top = max(float(v.max()) for v in mags.values())
    for ax, (k, umag) in zip(axes, sorted(mags.items())):
        im = ax.imshow(umag, origin="lower", extent=(0, L, 0, L), cmap="magma", vmin=0, vmax=top)
        ax.set_title(f"kappa = {k:g}: |u| at percolation (max {umag.max():.2f} mm)", fontsize=9)
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
    fig.colorbar(im, ax=axes[:2], label="|u| [mm]")
    for k, r in sorted(runs.items()):
        s = r["series"]
        axes[2].plot(s["time"] * r["config"]["injection"]["rate"] * 1e6, s["p_in"], lw=0.6, label=f"kappa = {k:g}")
    axes[2].set_xlabel("injected volume [cm^3]")
    axes[2].set_ylabel("P_in [Pa]")
    axes[2].legend(fontsize=8)
    axes[2].grid(alpha=0.3, lw=0.5)
    p = os.path.join(out, f"large_n{n}_kappa.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def shear_section(runs: dict, n: int, figure: str, shared: bool = False) -> list[str]:
    """The N x N run with tangential springs beside the one without (docs/model.md section 14)."""
    rows = []
    for k, r in sorted(runs.items()):
        s = r["series"]
        u = r["final"]["displacement"].astype(float)
        wall = float(s["wall_time"][-1])
        rows.append([f"{k:g}", len(s["step"]), f"{wall / 60:.1f} min", f"{s['saturation'][-1]:.4f}",
                     f"{s['p_in'][-1]:.1f}", f"{s['max_displacement'].max() * 1e3:.3f} mm = "
                     f"{s['max_displacement'].max() / (2 * A):.2f} l", f"{plus_index(u):.2f}",
                     f"{np.mean(s['mech_iterations']):.2f}", f"{np.mean(s['mech_ksp_iterations']):.1f}",
                     int(np.max(s["n_open_contacts"])), int(np.max(s.get("n_unbonded", [0]))), loose_settings(r)])
    k1 = max(runs)
    lines = [f"## Tangential springs: kappa = {k1:g} beside kappa = 0 at N = {n}", "",
             f"The same {n} x {n} run (the reference physics, batched step, seed 1, 2 ranks) without tangential "
             f"springs (the independent chains of the paper's model) and with them at kappa = {k1:g} "
             "(`mechanics.shear_ratio`, k_t = kappa K(h0); kappa = 1 is the isotropic plane of docs/model.md "
             "section 14). "
             "The \"+\" index is the mean |u| of the nodes within 2 spacings of the two lattice axes through the "
             "inlet over that of the other nodes, both N/8 to 3N/8 from the centre (`plus_index`): 1 for a "
             "radially symmetric field.", "",
             *markdown_table(["kappa", "steps", "wall time", "saturation at percolation", "P_in at percolation [Pa]",
                              "largest displacement", "\"+\" index", "Newton its per step", "mechanics KSP its per step",
                              "max open contacts", "max unbonded contacts", "loose rtol, factor"], rows),
             "", f"![kappa = 0 and 1]({figure})", ""]
    (_, r0), (_, r1) = sorted(runs.items())[:2]
    p0, p1 = plus_index(r0["final"]["displacement"].astype(float)), plus_index(r1["final"]["displacement"].astype(float))
    u0, u1 = r0["series"]["max_displacement"].max(), r1["series"]["max_displacement"].max()
    lines += [f"With tangential springs a pressurised grain pushes on all its neighbours, not only on its two "
              f"chains: the \"+\" index goes from {p0:.2f} to {p1:.2f} and the largest displacement from "
              f"{u0 * 1e3:.3f} to {u1 * 1e3:.3f} mm (x{u1 / u0:.2f}). P_in at percolation: "
              f"{r0['series']['p_in'][-1]:.1f} -> {r1['series']['p_in'][-1]:.1f} Pa; saturation "
              f"{r0['series']['saturation'][-1]:.4f} -> {r1['series']['saturation'][-1]:.4f}.", ""]
    if len({loose_settings(r) for r in runs.values()}) > 1:
        lines += ["The two runs' loose pressure solves differ (last column; docs/model.md section 3), so their "
                  "wall times and CG iterations do not compare; their steps and fields differ by the tangential "
                  "springs alone, since the accepted pressure of a step does not depend on the loose solves.", ""]
    if shared:
        lines += ["The machine was not reserved for these runs: other work shared its two cores, unevenly, so "
                  "their wall times are upper bounds and their ratio is not the cost of the tangential springs "
                  "(that is measured side by side in docs/performance-notes.md, \"The kept mechanics "
                  "preconditioner\").", ""]
    return lines


def splice_shear_section(doc: str, section: list[str]) -> list[str]:
    """The document as it stands with its tangential-spring section written (again): in place of
    the old one, else before "## What changes with size", else at the end."""
    with open(doc) as fh:
        old = fh.read().splitlines()
    start = next((i for i, line in enumerate(old) if line.startswith("## Tangential springs")), None)
    if start is None:
        at = next((i for i, line in enumerate(old) if line.startswith("## What changes with size")), len(old))
        return old[:at] + section + old[at:]
    end = next((i for i, line in enumerate(old) if i > start and line.startswith("## ")), len(old))
    return old[:start] + section + old[end:]


def _end_step(ended: str, step) -> int:
    """The last step of a part, from how it ended (see parts_of)."""
    if ended == "percolated":
        return int(step[-1])
    words = ended.replace(" kept by a checkpoint", "").split()
    return int(words[-1])              # "... at step K", "... up to step K", "... redone from step K"


def part_table(series: dict, parts: list[tuple[str, str]]) -> list[str]:
    """Steps, wall time and seconds per step of each part of a run, from its series and log.  A
    part that was killed without a checkpoint (no "stopped by" line) left nothing in the series:
    its steps were redone by the next part from the last checkpoint."""
    step, wall = series["step"], series["wall_time"]

    def at(k):                               # wall time at the end of step k (0 before the first)
        i = np.searchsorted(step, k, side="right") - 1
        return float(wall[i]) if i >= 0 else 0.0
    rows = []
    for a, b in parts:
        k0 = int(a.split()[-1])
        k1 = _end_step(b, step)
        w = at(k1) - at(k0)
        rows.append([k0, k1, k1 - k0, f"{w / 60:.1f}", f"{w / max(k1 - k0, 1):.2f}", b])
    if not rows:
        return []
    return [*markdown_table(["part from step", "to step", "steps", "wall time [min]", "s per step", "ended"], rows),
            "",
            "The cost of a step grows with the front: more pores fill per batched step, and more pressure "
            "solves per step find the open set (`series/active_set_iterations`). A part killed without a "
            "checkpoint lost the steps after its last one; they were redone by the next part and are counted "
            "once, so the wall time above is that of the steps kept, not of all the computing done.", ""]


# ------------------------------------------------------------------------------------ document
def loose_settings(r: dict) -> str:
    """The loose pressure solves a run ran with: "rtol, factor" of its configuration (a record
    written before solver.flow_inexact_factor existed ran with the fixed loose tolerance)."""
    solver = r["config"].get("solver", {})
    return f"{solver.get('flow_inexact_rtol', 1e-4):g}, {solver.get('flow_inexact_factor', 1.0):g}"


def runs_table(runs: dict) -> list[str]:
    """One row per run: size, steps, its own wall time, the pressure solves and CG iterations per
    step with the loose solves' tolerances they ran with, peak memory, file sizes and parts."""
    rows = []
    for n, r in sorted(runs.items()):
        s, at = r["series"], r["attrs"]
        wall = float(s["wall_time"][-1])
        mem = int(at.get("peak_memory", 0))
        parts = r["parts"]
        took = f"{wall / 60:.1f} min" if wall >= 120 else f"{wall:.1f} s"
        rows.append([n, n * n, len(s["step"]), took, f"{wall / len(s['step']):.3f}",
                     f"{np.mean(s['active_set_iterations']):.2f}", f"{np.mean(s['flow_iterations']):.1f}",
                     loose_settings(r),
                     f"{mem / 2**20:.0f} MiB", f"{mem / n / n:.0f}", f"{r['run_h5'] / 2**20:.1f} MiB",
                     f"{r['bytes'] / 2**20:.1f} MiB", len(parts)])
    return markdown_table(["N", "pores", "steps", "wall time", "s per step", "pressure solves per step",
                           "CG iterations per step", "loose rtol, factor", "peak memory (all ranks)", "B per pore",
                           "run.h5", "run dir (with checkpoints)", "parts"], rows)


def size_table(runs: dict) -> list[str]:
    """What changes with N: saturation and P_in at percolation, the largest deformation."""
    rows = []
    for n, r in sorted(runs.items()):
        s = r["series"]
        rows.append([n, f"{s['saturation'][-1]:.4f}", f"{s['p_in'][-1]:.1f}", f"{s['p_in'].max():.1f}",
                     f"{s['max_displacement'].max() * 1e3:.3f} mm = {s['max_displacement'].max() / 2e-3:.2f} l",
                     f"{s['max_contraction'].max() * 1e3:.3f} mm = {s['max_contraction'].max() / 1e-3:.2f} a",
                     f"{s['max_aperture_change'].max() * 1e6:.1f} um", s["n_trapped"][-1]])
    return markdown_table(["N", "saturation at percolation", "P_in at percolation [Pa]", "max P_in [Pa]",
                           "largest displacement", "largest contraction", "max aperture change", "trapped pores"],
                          rows)


def size_discussion(runs: dict) -> list[str]:
    """The smallest against the largest run, and where the small-displacement model strains."""
    lines = []
    ns = sorted(runs)
    lo, hi = runs[ns[0]]["series"], runs[ns[-1]]["series"]
    h = {n: r["series"]["max_contraction"].max() / 1e-3 for n, r in runs.items()}
    if len(ns) > 1:
        k = ns[-1] / ns[0]
        grow = (hi["max_displacement"].max() / lo["max_displacement"].max())
        lines += ["", f"From N = {ns[0]} to N = {ns[-1]} (x{k:.1f} in size): P_in at percolation "
                  f"{lo['p_in'][-1]:.0f} -> {hi['p_in'][-1]:.0f} Pa (x{hi['p_in'][-1] / lo['p_in'][-1]:.2f}), saturation at percolation "
                  f"{lo['saturation'][-1]:.3f} -> {hi['saturation'][-1]:.3f}; the largest grain displacement grows "
                  f"x{grow:.1f} (like N^{np.log(grow) / np.log(k):.2f}), while the largest contraction of a contact "
                  f"stays between {min(h.values()):.2f} a and {max(h.values()):.2f} a, below the warning threshold "
                  "`mechanics.warn_contraction` (0.5 a): the grains translate with their chains more than they "
                  "squeeze their contacts."]
    u = {n: r["series"]["max_displacement"].max() / 2e-3 for n, r in runs.items()}
    strained = [n for n in sorted(u) if u[n] >= 0.5]
    lines += ["",
              "Where the model's assumptions strain: the lattice is topologically fixed and the contacts stay "
              "Hertzian whatever the displacement, but the grain displacements grow with the lattice, because "
              "a pressurised region pushes on chains of contacts that reach to the fixed outer ring and their "
              "compressions add up. " + (
                  f"From N = {strained[0]} on, grains move by half a grain spacing or more (largest "
                  f"{max(u.values()):.2f} l at N = {max(u, key=u.get)}); the run warns when that happens "
                  "(`mechanics.warn_displacement`), and results there are outside the small-displacement model."
                  if strained else "No run here moved a grain by half a spacing."),
              ""]
    return lines


def shear_runs(work: str, n: int, kappa: float, records: str) -> dict:
    """{kappa: run} of the N x N runs without and with tangential springs that exist (run or record)."""
    return {k: r for k in (0.0, kappa) if (r := load(work, n, records, k)) is not None}


def document(work: str, sizes: list[int], np_: int, doc: str, records: str, shared: bool = False,
             kappa_n: int | None = None, kappa: float = 1.0) -> None:
    """docs/large-domain.md (and its figures beside it) from the finished runs in ``work`` and, for
    the sizes not finished there, from their records in ``records``."""
    runs = {n: r for n in sizes if (r := load(work, n, records)) is not None}
    if not runs:
        sys.exit("no finished run and no record to document")
    figdir = os.path.join(os.path.dirname(doc), "figures")
    os.makedirs(figdir, exist_ok=True)
    big = max(runs)
    rel = lambda p: os.path.relpath(p, os.path.dirname(doc))
    figs = figures(runs[big], big, figdir)
    vs_n = size_figure(runs, figdir)
    seed = runs[big]["config"]["lattice"]["seed"]
    lines = [
        "# Large domains",
        "",
        f"Generated by `scripts/large_domain.py` ({time.strftime('%Y-%m-%d')}, {np_} ranks, this project's "
        "2-core machine). Every run is the reference physics (runs/reference.toml: E* = 50 kPa, sigma0 = 1 kPa, "
        f"mu_in = 10 mPa s, sigma = 45 mN/m, lambda = 0.3, seed {seed}) with the batched step "
        "(`run.step_rule = \"batched\"`, theta = 0.1, docs/model.md section 4), to percolation. The loose "
        "pressure solves of a run's active-set search start at `solver.flow_inexact_rtol` and tighten by "
        "`solver.flow_inexact_factor` with each one (docs/model.md section 3): 5e-4 and 0.4 for the batched "
        "step since 2026-12-24, a fixed 1e-4 before; the table gives each run's.",
        "",
        "## Runs",
        "",
        *runs_table(runs),
        "",
        "Each run's record (docs/records/large_nN: its configuration, series as CSV, initial and final "
        "fields at single precision) is what this page is drawn from when the run directory is gone: "
        "`scripts/large_domain.py --doc-only` regenerates it from a clean checkout.",
    ]
    parts = runs[big]["parts"]
    lines += ["", f"The {big} x {big} run in parts, as a batch job runs it (`--walltime` on the first part, "
              "then `hmpnm run --restart DIR`): " + "; ".join(f"from {a} to {b}" for a, b in parts) + ".",
              "The wall time is the run's own (`series/wall_time`, summed over the parts; start-up of each part "
              "not included). Peak memory is the largest part's sum of the ranks' peak resident set sizes "
              "(the `peak_memory` attribute).", ""]
    lines += part_table(runs[big]["series"], parts)
    if shared:
        lines += ["The machine was not reserved for these runs: during parts of them its two cores also ran "
                  "other work (test suites, benchmarks, other runs), so the seconds per step of a part are an upper "
                  "bound of the run's own cost, and its wall time an upper bound of the run's.", ""]
    lines += ["## The largest run", "", f"![saturation]({rel(figs[0])})", "", f"![deformation]({rel(figs[1])})", "",
              f"![series]({rel(figs[2])})", ""]
    shear = {} if kappa_n is None else shear_runs(work, kappa_n, kappa, records)
    if len(shear) == 2:
        lines += shear_section(shear, kappa_n, rel(shear_figure(shear, kappa_n, figdir)), shared)
    lines += ["## What changes with size", "", f"![versus N]({rel(vs_n)})", "", *size_table(runs)]
    lines += size_discussion(runs)
    write_doc(doc, lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 128, 256, 512])
    ap.add_argument("--np", dest="np_", type=int, default=2)
    ap.add_argument("--work", default=os.path.join(ROOT, "output", "large"))
    ap.add_argument("--first-part", default="00:30:00", help="--walltime of the largest run's first part")
    ap.add_argument("--doc", default=os.path.join(ROOT, "docs", "large-domain.md"))
    ap.add_argument("--doc-only", action="store_true", help="no runs: the document from the work folder and the records")
    ap.add_argument("--records", default=os.path.join(ROOT, "docs", "records"),
                    help="the runs' records: read for sizes not finished in --work, rewritten for those that are")
    ap.add_argument("--shared-machine", action="store_true",
                    help="say in the document that other work shared the machine during the runs")
    ap.add_argument("--kappa-beside", type=int, metavar="N",
                    help="also run N x N with tangential springs (mechanics.shear_ratio = --kappa) and document it "
                         "beside the kappa = 0 run of that size")
    ap.add_argument("--kappa", type=float, default=1.0, help="the shear ratio of --kappa-beside (default 1)")
    ap.add_argument("--kappa-only", action="store_true",
                    help="with --kappa-beside: only that pair, its section written into the document as it stands")
    args = ap.parse_args()
    os.makedirs(args.work, exist_ok=True)
    if args.kappa_only:
        if args.kappa_beside is None:
            sys.exit("--kappa-only needs --kappa-beside N")
        n = args.kappa_beside
        if not args.doc_only:
            for k in (0.0, args.kappa):
                if load(args.work, n, args.records, k) is None:
                    run(n, args.np_, args.work, None, k)
        shear = shear_runs(args.work, n, args.kappa, args.records)
        if len(shear) < 2:
            sys.exit(f"N = {n}: the kappa = 0 and kappa = {args.kappa:g} runs are not both finished or recorded")
        figdir = os.path.join(os.path.dirname(args.doc), "figures")
        os.makedirs(figdir, exist_ok=True)
        figure = os.path.relpath(shear_figure(shear, n, figdir), os.path.dirname(args.doc))
        write_doc(args.doc, splice_shear_section(args.doc, shear_section(shear, n, figure, args.shared_machine)))
        return
    if not args.doc_only:
        for n in sorted(args.sizes):
            run(n, args.np_, args.work, args.first_part if n == max(args.sizes) else None)
        if args.kappa_beside is not None and load(args.work, args.kappa_beside, args.records, args.kappa) is None:
            run(args.kappa_beside, args.np_, args.work, None, args.kappa)
    document(args.work, sorted(args.sizes), args.np_, args.doc, args.records, args.shared_machine,
             args.kappa_beside, args.kappa)


if __name__ == "__main__":
    main()
