"""The phase diagram of drainage on this model, and of the deformable medium: docs/phase-diagram.md.

    /usr/bin/python3 scripts/phase_diagram.py                # N = 128, 3 seeds, 2 ranks
    /usr/bin/python3 scripts/phase_diagram.py --n 64 --seeds 1 --np 2 --work output/phase
    /usr/bin/python3 scripts/phase_diagram.py --doc-only     # redo the document from the sweeps
    /usr/bin/python3 scripts/phase_diagram.py --from-json output/phase/phase_diagram.json   # from the numbers

1. Rigid lattice (runs/rigid.toml), a Lenormand-style map over log10 Ca x log10 M, the viscosity
   ratio M = mu_in / mu_def from 1e-2 to 1e2 (mu_def = 1 mPa s) and the capillary number
   Ca = mu_in q / (sigma N^2 l t) (docs/model.md section 7) set by the rate q, several seeds; one
   `hmpnm sweep` (zip of mu_in and q, times the seeds).  Each cell: saturation at percolation and
   the fractal dimension of the invaded pattern (docs/model.md section 12).
2. References on the same lattices (the same apertures, from the same seeds): invasion
   percolation with and without trapping from the inlet block to breakthrough (pure numpy and a
   heap, computed here), so that each regime is compared with what the same network gives, not only
   with asymptotic values from the literature.
3. The deformable medium at the reference fluids: a map over the confining stress sigma0 and the
   contact modulus E* (one `hmpnm sweep`), with the open contacts, the extent of the opened contacts,
   the drop of P_in against the rigid lattice, and the patterns, ordered by the ratio of the typical
   capillary entry pressure 4 sigma / a to sigma0.
Sweeps continue where they stopped (`--reuse` is the default; `--fresh` starts them again).

The numbers the document reports are measured from the sweeps into ``WORK/phase_diagram.json``
(the figures are drawn from the runs at the same time); the document is written from that file
alone, so that ``--from-json`` writes it again without the runs.
"""
from __future__ import annotations

import argparse
import heapq
import math
import os
import shutil
import subprocess
import sys
import time

import numpy as np

from _common import (ROOT, load_json, log, markdown_table, pyplot, read_run, run_sweep, save_json,
                     sweep_rows, write_doc)                      # (puts the repository root on sys.path)
import _fracturing_map as fracturing_map
from hmpnm_petsc.grid.disorder import global_apertures, inlet_indices
from hmpnm_petsc.physics.patterns import box_counting_dimension, invaded, jaccard_index, mass_radius_dimension

LOG_CA = (-10, -9, -8, -7, -6)      # at N = 128: capillary (-10) to viscous dominated (-6)
LOG_M = (-2, -1, 0, 1, 2)
SIGMA0 = (50.0, 100.0, 200.0, 400.0, 1000.0, 3000.0)   # Pa
MODULI = (5.0e4, 5.0e5)                                 # Pa
KAPPAS = (0.0, 1.0)                                     # mechanics.shear_ratio: chains, the isotropic plane
CORNER_N, CORNER_SIGMA0 = 128, (50.0, 100.0)            # the fracturing corner again on a larger lattice
STIFF_MODULUS = 5.0e6                                   # Pa: the stiff medium of the seed's Fig. 2b
A, SIGMA, MU_DEF, LAMBDA = 1.0e-3, 0.045, 1.0e-3, 0.3
P_C = 4 * SIGMA / A     # entry pressure of a throat of the mean radius a/2 [Pa]
RIGID = os.path.join(ROOT, "runs", "rigid.toml")


def _definition(text: str) -> list[str]:
    """A sweep file's lines with the base run file named by its file name only: the same sweep
    written by two checkouts of the repository (a frozen copy running it, the one writing the
    document) is one sweep."""
    return [f"base = {os.path.basename(line.split('=', 1)[1].strip().strip(chr(34)))}"
            if line.startswith("base =") else line for line in text.splitlines()]


def sweep(name: str, body: str, work: str, np_: int, fresh: bool) -> tuple[str, list[dict]]:
    """Run one sweep (continuing it if it exists); returns its directory and the rows of its summary."""
    out = os.path.join(work, name)
    if fresh:
        shutil.rmtree(out, ignore_errors=True)
    os.makedirs(work, exist_ok=True)
    path = os.path.join(work, f"{name}.toml")
    kept = os.path.join(out, "sweep.toml")
    if os.path.exists(kept) and _definition(open(kept).read()) != _definition(body):
        sys.exit(f"{out} holds another sweep than the one this script defines now: move it away, or "
                 f"give --fresh to start it again")
    with open(path, "w") as fh:
        fh.write(body)
    t = time.perf_counter()
    code = run_sweep(path, out, np_, stdout=subprocess.DEVNULL).returncode
    took = time.perf_counter() - t
    log(f"{name}: exit {code} after {took:.0f} s")
    # The time the sweeps took, kept beside them, so that a --doc-only run still reports it.
    times_path = os.path.join(work, "times.json")
    times = load_json(times_path) if os.path.exists(times_path) else {}
    if took > 5 or name not in times:
        times[name] = times.get(name, 0.0) + took if took > 5 else took
    save_json(times_path, times)
    if code not in (0, 3):                     # 3: some case failed, which is a result here
        sys.exit(f"sweep {name} stopped (exit {code}); run the script again to continue it")
    return out, sweep_rows(out)


# ------------------------------------------------------------------ 1. the rigid map
def capillary_number(n: int, mu_in: float, rate: float) -> float:
    """Ca of a case of the rigid map (Config.capillary_number of runs/rigid.toml with the map's
    settings: N, mu_in [Pa s], q [m^3/s])."""
    from hmpnm_petsc.core.config import Config
    return Config.load(RIGID, [f"lattice.n={n}", f"fluids.mu_in={mu_in!r}", f"injection.rate={rate!r}",
                               f"fluids.mu_def={MU_DEF!r}", f"fluids.ift={SIGMA!r}"]).capillary_number


def rigid_body(n: int, seeds) -> str:
    """The sweep file of the rigid map: log10 M x log10 Ca, zipped, times the seeds."""
    l, t = 2 * A, 2 * A
    mus, rates = [], []
    for lm in LOG_M:
        for lc in LOG_CA:
            mu = MU_DEF * 10.0 ** lm
            # Ca is linear in q: q = Ca sigma N^2 l t / mu_in, written out in the operation order the
            # existing sweep files were written with (a sweep whose file changes is started again);
            # checked against the configuration's own definition.
            rate = 10.0 ** lc * SIGMA * n * n * l * t / mu
            if not math.isclose(capillary_number(n, mu, rate), 10.0 ** lc, rel_tol=1e-9):
                raise RuntimeError(f"q = {rate!r} does not give Ca = 1e{lc} under runs/rigid.toml's geometry")
            mus.append(mu)
            rates.append(rate)
    return (f'# written by scripts/phase_diagram.py: log10 M in {LOG_M} x log10 Ca in {LOG_CA}\n'
            f'base = "{RIGID}"\nranks_per_case = 1\nzip = true\n'
            f'seeds = [{", ".join(map(str, seeds))}]\n[set]\n"lattice.n" = {n}\n"output.progress_seconds" = 0\n'
            f'"fluids.mu_def" = {MU_DEF!r}\n"fluids.ift" = {SIGMA!r}\n"lattice.disorder" = {LAMBDA!r}\n'
            f'"run.step_rule" = "batched"\n[vary]\n'
            f'"fluids.mu_in" = [{", ".join(repr(m) for m in mus)}]\n'
            f'"injection.rate" = [{", ".join(repr(q) for q in rates)}]\n')


def final_pattern(directory: str) -> np.ndarray:
    """The saturation field of a run's last state (N x N)."""
    return read_run(directory, series=False, fields=("final",))["final"]["saturation"]


# ------------------------------------------------------------------ 2. invasion percolation on the same lattice
def invasion_percolation(n: int, seed: int, trapping: bool) -> np.ndarray:
    """Full-pore mask at breakthrough of invasion percolation from the inlet block of docs/model.md
    section 1, entry pressure 2 sigma / r of the run's own apertures (seed), with or without trapping
    (a defending cluster cut off from the outlet ring is never invaded)."""
    rx, ry = global_apertures(n, A, LAMBDA, seed)
    full = np.zeros((n, n), dtype=bool)
    ci, cj = inlet_indices(n)
    for j in cj:
        for i in ci:
            full[j, i] = True
    trapped = np.zeros((n, n), dtype=bool)
    heap, counter = [], 0

    def push_neighbours(i, j):
        nonlocal counter
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            a, b = i + di, j + dj
            if 0 <= a < n and 0 <= b < n and not full[b, a]:
                r = rx[j, min(i, a)] if dj == 0 else ry[min(j, b), i]
                heapq.heappush(heap, (2 * SIGMA / r, counter, a, b))
                counter += 1

    for j in cj:
        for i in ci:
            push_neighbours(i, j)
    if trapping:
        from scipy.ndimage import label
    while heap:
        _, _, i, j = heapq.heappop(heap)
        if full[j, i] or trapped[j, i]:
            continue
        full[j, i] = True
        if i in (0, n - 1) or j in (0, n - 1):
            break                                   # breakthrough
        push_neighbours(i, j)
        if trapping:
            # A fill can only cut off defending clusters next to it: label the defender once it has
            # at least two defending neighbours, and freeze the components without an outlet pore.
            near = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))]
            if sum(not full[b, a] and not trapped[b, a] for a, b in near) >= 2:
                lab, _ = label(~full & ~trapped)
                ring = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
                trapped |= (lab > 0) & ~np.isin(lab, ring)
    return full


# ------------------------------------------------------------------ 3. the deformable map
def _deformable_sweep(comment: str, n: int, seeds, vary: dict, fixed: dict | None = None) -> str:
    """A sweep file over mechanics keys at the reference fluids (one rank per case)."""
    lines = [f"# written by scripts/phase_diagram.py: {comment}",
             f'base = "{os.path.join(ROOT, "runs", "reference.toml")}"', "ranks_per_case = 1",
             f"seeds = [{', '.join(map(str, seeds))}]", "[set]", f'"lattice.n" = {n}',
             '"output.progress_seconds" = 0', '"output.every" = 0']
    lines += [f'"{k}" = {v}' for k, v in (fixed or {}).items()]
    lines += ["[vary]"] + [f'"{k}" = [{", ".join(repr(v) for v in values)}]' for k, values in vary.items()]
    return "\n".join(lines) + "\n"


def deformable_body(n: int, seeds) -> str:
    return _deformable_sweep("sigma0 x E* x kappa at the reference fluids", n, seeds,
                             {"mechanics.confining_stress": SIGMA0, "mechanics.modulus": MODULI,
                              "mechanics.shear_ratio": KAPPAS})


def corner_body(seeds) -> str:
    return _deformable_sweep("the fracturing corner on a larger lattice", CORNER_N, seeds,
                             {"mechanics.confining_stress": CORNER_SIGMA0, "mechanics.shear_ratio": KAPPAS},
                             {"mechanics.modulus": MODULI[0]})


def stiff_body(n: int, seeds) -> str:
    return _deformable_sweep("the same invader into a stiff medium (the seed's Fig. 2b)", n, seeds,
                             {"mechanics.confining_stress": CORNER_SIGMA0, "mechanics.shear_ratio": KAPPAS},
                             {"mechanics.modulus": STIFF_MODULUS})


def deformable_rigid_body(n: int, seeds) -> str:
    return (f'# written by scripts/phase_diagram.py: the rigid counterpart of the deformable map\n'
            f'base = "{os.path.join(ROOT, "runs", "reference.toml")}"\nranks_per_case = 1\n'
            f'seeds = [{", ".join(map(str, seeds))}]\n[set]\n"lattice.n" = {n}\n"output.progress_seconds" = 0\n'
            f'"mechanics.enabled" = false\n')


# ------------------------------------------------------------------ measuring
def measure_references(n: int, seeds) -> tuple[dict, dict]:
    """Invasion percolation with and without trapping on each seed's network: (saturation, D box
    counting, D mass-radius) per seed, and the invaded masks with trapping by seed."""
    ip = {"trapping": [], "no_trapping": []}
    masks = {}
    for s in seeds:
        for trap in (True, False):
            m = invasion_percolation(n, s, trap)
            ip["trapping" if trap else "no_trapping"].append(
                [float(m.sum() / n / n), box_counting_dimension(m), mass_radius_dimension(m)])
            if trap:
                masks[s] = m
    return ip, masks


def measure_rigid(n: int, rows: list[dict], rigid_dir: str, ip_masks: dict) -> list[dict]:
    """One entry per cell of the rigid map, in the order of the sweep's rows: log10 M and log10 Ca
    (``lm``, ``lc``), per finished seed (``seeds``) the saturation at percolation, D box counting and
    mass-radius, the Jaccard index with invasion percolation with trapping and the run directory;
    ``failed`` the runs that did not finish."""
    cells = {}
    for row in rows:
        mu, q = float(row["fluids.mu_in"]), float(row["injection.rate"])
        lm = int(round(np.log10(mu / MU_DEF)))
        lc = int(round(np.log10(capillary_number(n, mu, q))))
        cell = cells.setdefault((lm, lc), {"lm": lm, "lc": lc, "seeds": [], "sat": [], "d": [], "dmr": [], "jac": [],
                                           "dirs": [], "failed": 0})
        if row["status"] != "finished" or not row["saturation_at_percolation"]:
            cell["failed"] += 1
            continue
        directory = os.path.join(rigid_dir, row["directory"])
        S = invaded(final_pattern(directory))
        seed = int(row["lattice.seed"])
        cell["seeds"].append(seed)
        cell["sat"].append(float(row["saturation_at_percolation"]))
        cell["d"].append(box_counting_dimension(S))
        cell["dmr"].append(mass_radius_dimension(S))
        cell["jac"].append(jaccard_index(S, ip_masks[seed]))
        cell["dirs"].append(directory)
    return list(cells.values())


def measure(args, sweeps: dict, wall: float) -> dict:
    """Every number of the document's parts that ran, from their sweeps (name -> (directory, rows))."""
    m = {"n": args.n, "n_deformable": args.n_deformable, "seeds": list(args.seeds), "wall": wall,
         "date": time.strftime("%Y-%m-%d"), "part": args.part}
    if "rigid_map" in sweeps:
        ip, masks = measure_references(args.n, args.seeds)
        rigid_dir, rigid_rows = sweeps["rigid_map"]
        m.update(ip=ip, cells=measure_rigid(args.n, rigid_rows, rigid_dir, masks))
    if "deformable_map" in sweeps:
        m["deformable"] = fracturing_map.measure(sweeps)
    return m


# ------------------------------------------------------------------ checking
def classify(log_m: int, jaccard: float, sat: float, sat_ip: float) -> str:
    """Regime of a cell.  Capillary fingering (CF) where the invaded set is that of invasion
    percolation with trapping on the same network (mean Jaccard index >= 0.5): found, not assumed.
    Elsewhere viscosity has taken over, and Lenormand's criterion names the regime by the
    viscosity ratio: viscous fingering (VF) for M < 1, stable displacement (SD) for M >= 1 with a
    pattern more compact than invasion percolation (saturation > IP + 0.1); otherwise a crossover (x)."""
    if jaccard >= 0.5:
        return "CF"
    if log_m < 0:
        return "VF"
    if sat > sat_ip + 0.1:
        return "SD"
    return "x"


def rigid_map(m: dict) -> tuple[dict, dict, dict]:
    """From the measurements: the cells by (log10 M, log10 Ca), the mean of the references with
    trapping (True) and without (False), and the regime of every cell with a finished run."""
    cells = {(c["lm"], c["lc"]): c for c in m["cells"]}
    ip_mean = {True: np.array(m["ip"]["trapping"], dtype=float).mean(axis=0),
               False: np.array(m["ip"]["no_trapping"], dtype=float).mean(axis=0)}
    regime = {k: classify(k[0], np.mean(c["jac"]), np.mean(c["sat"]), ip_mean[True][0])
              for k, c in cells.items() if c["sat"]}
    return cells, ip_mean, regime


# ------------------------------------------------------------------ figures (from the runs)
def figures(m: dict, figdir: str) -> None:
    """phase_map.png and phase_corners.png (the rigid map), and section 2's figures
    (fracturing_map.py), in ``figdir``, from the measurements and the runs they name."""
    os.makedirs(figdir, exist_ok=True)
    if "cells" in m:
        cells, _, regime = rigid_map(m)
        map_figure(m, cells, regime, os.path.join(figdir, "phase_map.png"))
        corner_figure(m, cells, os.path.join(figdir, "phase_corners.png"))
    if "deformable" in m:
        fracturing_map.figures(m["deformable"], figdir)


def map_figure(m: dict, cells: dict, regime: dict, path: str) -> None:
    plt = pyplot()
    grid_s = np.full((len(LOG_CA), len(LOG_M)), np.nan)
    grid_d = np.full_like(grid_s, np.nan)
    for (lm, lc), c in cells.items():
        if c["sat"]:
            grid_s[LOG_CA.index(lc), LOG_M.index(lm)] = np.mean(c["sat"])
            grid_d[LOG_CA.index(lc), LOG_M.index(lm)] = np.mean(c["d"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), layout="constrained")
    for ax, grid, label in ((axes[0], grid_s, "saturation at percolation"), (axes[1], grid_d, "fractal dimension (box counting)")):
        im = ax.imshow(grid, origin="lower", cmap="viridis", aspect="auto",
                       extent=(LOG_M[0] - 0.5, LOG_M[-1] + 0.5, LOG_CA[0] - 0.5, LOG_CA[-1] + 0.5))
        fig.colorbar(im, ax=ax, label=label)
        for (lm, lc), r in regime.items():
            v = grid[LOG_CA.index(lc), LOG_M.index(lm)]
            ax.text(lm, lc, f"{v:.2f}\n{r}", ha="center", va="center", fontsize=7, color="w")
        ax.set_xlabel("log10 M")
        ax.set_ylabel("log10 Ca")
        ax.set_title(f"{label}, mean of {len(m['seeds'])} seeds, N = {m['n']}", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def corner_figure(m: dict, cells: dict, path: str) -> None:
    """The patterns of the map's four corners (lowest seed) and invasion percolation (first seed)."""
    plt = pyplot()
    corners = [(LOG_M[0], LOG_CA[-1]), (LOG_M[-1], LOG_CA[-1]), (LOG_M[0], LOG_CA[0]), (LOG_M[-1], LOG_CA[0])]
    fig, axes = plt.subplots(1, 6, figsize=(16, 3.0), layout="constrained")
    for ax, (lm, lc) in zip(axes, corners):
        c = cells.get((lm, lc))
        if c and c["dirs"]:
            ax.imshow(final_pattern(c["dirs"][c["seeds"].index(min(c["seeds"]))]), origin="lower", cmap="Blues",
                      vmin=0, vmax=1)
        ax.set_title(f"log M = {lm}, log Ca = {lc}", fontsize=8)
    for ax, trap in zip(axes[4:], (True, False)):
        ax.imshow(invasion_percolation(m["n"], m["seeds"][0], trap), origin="lower", cmap="Blues", vmin=0, vmax=1)
        ax.set_title(f"IP {'with' if trap else 'without'} trapping", fontsize=8)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------ the document (from the measurements)
def document(m: dict, doc: str) -> list[str]:
    """docs/phase-diagram.md from the measurements alone (the figures are referenced beside ``doc``)."""
    n, seeds = m["n"], m["seeds"]
    rel = lambda name: os.path.relpath(os.path.join(os.path.dirname(doc), "figures", name), os.path.dirname(doc))
    lines = [
        "# Phase diagram",
        "",
        f"Generated by `scripts/phase_diagram.py --n {n}` ({m['date']}; the sweeps took {m['wall'] / 60:.0f} "
        "minutes on the 2 cores of this project's machine, which other work shared part of the time; every run "
        "through `hmpnm sweep`). Every number below is computed "
        "by the script from the runs.",
        "",
        "## 1. Drainage on the rigid lattice: a Lenormand map",
        "",
        f"Rigid lattice (runs/rigid.toml), N = {n}, lambda = {LAMBDA}, sigma = {SIGMA} N/m, mu_def = 1 mPa s, seeds "
        f"{', '.join(map(str, seeds))}. M = mu_in / mu_def is set by mu_in, Ca = mu_in q / (sigma N^2 l t) by the rate q "
        "(docs/model.md section 7). Each cell: the mean over the seeds of the saturation at percolation and of the "
        "fractal dimension of the invaded pattern (box counting over boxes of 2 to N/8 pores, docs/model.md "
        "section 12), and the regime it is classified as (below).",
        "",
        f"![phase map]({rel('phase_map.png')})",
        "",
        f"![patterns at the corners and invasion percolation]({rel('phase_corners.png')})",
        "",
    ]
    cells, ip_mean, regime = rigid_map(m)
    lines += rigid_table(cells, regime)
    lines += rigid_discussion(n, cells, ip_mean, regime)
    lines += fracturing_map.section(m["deformable"], rel, m["n_deformable"], m["seeds"])
    return lines


def splice_section_2(m: dict, doc: str) -> list[str]:
    """The document as it stands with its section 2 written again (``--part deformable``)."""
    rel = lambda name: os.path.relpath(os.path.join(os.path.dirname(doc), "figures", name), os.path.dirname(doc))
    with open(doc) as fh:
        old = fh.read().splitlines()
    start = next(i for i, line in enumerate(old) if line.startswith("## 2."))
    end = next((i for i, line in enumerate(old) if i > start and line.startswith("## ")), len(old))
    return old[:start] + fracturing_map.section(m["deformable"], rel, m["n_deformable"], m["seeds"]) + old[end:]


def rigid_table(cells: dict, regime: dict) -> list[str]:
    rows = []
    for lm in LOG_M:
        for lc in LOG_CA:
            c = cells.get((lm, lc))
            if c is None:
                continue
            if c["sat"]:
                sd = np.std(c["sat"], ddof=1) if len(c["sat"]) > 1 else 0.0
                rows.append([lm, lc, f"{np.mean(c['sat']):.3f} +- {sd:.3f}", f"{np.mean(c['d']):.3f}",
                             f"{np.mean(c['dmr']):.3f}", f"{np.mean(c['jac']):.2f}", regime[(lm, lc)], c["failed"]])
            else:
                rows.append([lm, lc, "-", "-", "-", "-", "-", c["failed"]])
    return markdown_table(["log10 M", "log10 Ca", "saturation (mean +- std)", "D box counting", "D mass-radius",
                           "Jaccard with IP", "regime", "failed runs"], rows)


def rigid_discussion(n: int, cells: dict, ip_mean: dict, regime: dict) -> list[str]:
    """The regimes, the references on the same lattices and what each regime's cells give."""
    tp, ntp = ip_mean[True], ip_mean[False]
    lowest = cells.get((0, LOG_CA[0]))
    jaccard = sorted(zip(lowest["seeds"], lowest["jac"])) if lowest else []
    counts = {r: sum(v == r for v in regime.values()) for r in ("CF", "VF", "SD", "x")}
    lines = [
        "",
        "Regimes: **CF** capillary fingering where the invaded set is that of invasion percolation with "
        "trapping on the same network (mean Jaccard index >= 0.5, found, not assumed); elsewhere viscosity has "
        "taken over and Lenormand's criterion names the regime by the viscosity ratio: **VF** viscous "
        "fingering for M < 1, **SD** stable displacement for M >= 1 with a pattern more compact than invasion "
        "percolation (saturation more than 0.1 above it), **x** a crossover. The rigid map uses the batched "
        "step (docs/model.md section 4), which fills one pore at a time wherever one throat at a time opens, "
        "as in the capillary limit. Cells: " + ", ".join(f"{v} {k}" for k, v in counts.items()) + ".",
        "",
        "### References on the same lattices",
        "",
        *markdown_table(["reference", "saturation at breakthrough", "D box counting", "D mass-radius",
                         "literature (asymptotic)"],
                        [["invasion percolation with trapping", f"{tp[0]:.3f}", f"{tp[1]:.3f}", f"{tp[2]:.3f}",
                          "1.82-1.85"],
                         ["invasion percolation without trapping", f"{ntp[0]:.3f}", f"{ntp[1]:.3f}", f"{ntp[2]:.3f}",
                          "1.89 (91/48)"],
                         ["viscous fingering (DLA-like)", None, None, None, "1.6-1.7"],
                         ["stable displacement", None, None, None, "2"]]),
        "",
    ]
    if jaccard:
        lines += [f"The capillary limit, pore for pore: at log10 Ca = {LOG_CA[0]}, M = 1 the invaded set of the model "
                  "and that of invasion percolation with trapping on the same network have the Jaccard index "
                  + ", ".join(f"{j:.3f} (seed {s_})" for s_, j in jaccard) + ".", ""]
    return lines + regime_lines(n, cells, tp, regime)


def regime_lines(n: int, cells: dict, tp, regime: dict) -> list[str]:
    """What the cells of each regime give against invasion percolation and the literature."""
    lines = []
    cf = [k for k, v in regime.items() if v == "CF"]
    if cf:
        dcf = np.mean([np.mean(cells[k]["d"]) for k in cf])
        scf = np.mean([np.mean(cells[k]["sat"]) for k in cf])
        lines += [f"In the capillary-fingering cells the model gives D = {dcf:.3f} and saturation {scf:.3f}, against "
                  f"{tp[1]:.3f} and {tp[0]:.3f} for invasion percolation with trapping on the same networks: the "
                  "model's capillary limit is invasion percolation with trapping, so the gap to the literature's "
                  "1.82-1.85 is finite size (a breakthrough pattern on a lattice of N = "
                  f"{n} pores a side, boxes up to N/8) and the boundary (the run ends when the pattern first "
                  "touches the outlet ring), not physics.", ""]
    vf = [k for k, v in regime.items() if v == "VF"]
    if vf:
        dvf = min(np.mean(cells[k]["d"]) for k in vf)
        lines += [f"Viscous fingering: the sparsest cells reach D = {dvf:.3f}, toward the DLA-like 1.6-1.7; at "
                  "breakthrough on this lattice size the fingers are few and short, and a square lattice makes "
                  "them follow the axes (anisotropy), so the asymptotic value is approached from above.", ""]
    sd_ = [k for k, v in regime.items() if v == "SD"]
    if sd_:
        dsd = max(np.mean(cells[k]["d"]) for k in sd_)
        lines += [f"Stable displacement: the most compact cells reach D = {dsd:.3f} (-> 2), saturation "
                  f"{max(np.mean(cells[k]['sat']) for k in sd_):.3f} at breakthrough (a compact front that "
                  "touches the outlet ring on its sides first).", ""]
    return lines


def run_sweeps(args, fresh: bool) -> dict:
    """The sweeps of the parts asked for, in the order their results are needed (each continues
    where it stopped): name -> (directory, rows)."""
    todo = []
    if args.part == "all":
        todo.append(("rigid_map", rigid_body(args.n, args.seeds)))
    if args.part in ("all", "deformable"):
        todo += [("deformable_map", deformable_body(args.n_deformable, args.seeds)),
                 ("deformable_rigid", deformable_rigid_body(args.n_deformable, args.seeds)),
                 ("stiff_medium", stiff_body(args.n_deformable, args.seeds)),
                 ("fracturing_corner", corner_body(args.seeds[:1]))]
    if args.doc_only:
        return {name: (os.path.join(args.work, name), sweep_rows(os.path.join(args.work, name))) for name, _ in todo
                if os.path.exists(os.path.join(args.work, name, "summary.csv"))}
    return {name: sweep(name, body, args.work, args.np_, fresh) for name, body in todo}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=128, help="pores a side of the rigid map (>= 64 for D)")
    ap.add_argument("--n-deformable", type=int, default=64)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--np", dest="np_", type=int, default=2)
    ap.add_argument("--work", default=os.path.join(ROOT, "output", "phase"))
    ap.add_argument("--doc", default=os.path.join(ROOT, "docs", "phase-diagram.md"))
    ap.add_argument("--fresh", action="store_true", help="start the sweeps again")
    ap.add_argument("--doc-only", action="store_true",
                    help="measure and write from the sweeps as they stand (none is run or continued)")
    ap.add_argument("--part", choices=("all", "deformable"), default="all",
                    help="deformable: section 2 only (its sweeps, measures and figures; section 1 of the document "
                         "is kept as it is)")
    ap.add_argument("--sweeps-only", action="store_true", help="run (or continue) the sweeps, measure nothing")
    ap.add_argument("--from-json", metavar="FILE",
                    help="write the document from saved measurements (WORK/phase_diagram.json): no runs, no figures")
    args = ap.parse_args()
    if args.from_json:
        m = load_json(args.from_json)
        write_doc(args.doc, document(m, args.doc) if m.get("part", "all") == "all" else splice_section_2(m, args.doc))
        return
    fresh = args.fresh and not args.doc_only
    sweeps = run_sweeps(args, fresh)
    if args.sweeps_only:
        return
    times = os.path.join(args.work, "times.json")
    wall = sum(load_json(times).values()) if os.path.exists(times) else 0.0
    m = measure(args, sweeps, wall)
    save_json(os.path.join(args.work, "phase_diagram.json"), m)
    figures(m, os.path.join(os.path.dirname(args.doc), "figures"))
    write_doc(args.doc, document(m, args.doc) if args.part == "all" else splice_section_2(m, args.doc))


if __name__ == "__main__":
    main()
