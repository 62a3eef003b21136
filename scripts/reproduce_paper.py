#!/usr/bin/env python3
"""Reproduce the paper's numerical study (Jeon et al., section 3.2, Figs. 5-7) and write docs/results.md.

    python scripts/reproduce_paper.py [--np 2] [--out out/paper] [--reuse]
    python scripts/reproduce_paper.py --from-json out/paper/results.json   # the document again, no runs

Runs every case of runs/ that the paper's figures need (reference, stiff, low IFT, the viscosity
sweep, the rigid counterpart, the single-phase injection, the fracturing-onset case), each for seeds
1, 2 and 3, as one ``mpirun -n NP hmpnm sweep`` (cases on one rank each, NP at a time), then draws
docs/figures/*.png in the paper's arrangement from seed 1 and writes docs/results.md: the figures, a
table of every case's summary with the mean and standard deviation over the seeds, and a discussion
of each trend of docs/model.md section 11 whose numbers (and verdicts) are computed here from the
runs, never typed in.  Then the 3D section: soft, stiff and rigid runs of runs/reference_3d.toml at
N = ``--n3d`` (48) on NP ranks.  ``--reuse`` continues the sweep in OUT (and keeps finished 3D runs)
instead of starting afresh.  The numbers are measured from the runs into ``OUT/results.json`` and
the document is written from that file alone (``--from-json`` writes it again; the figures are
drawn from the runs, so it leaves them as they are).
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time

import numpy as np

from _common import (ROOT, cli_cmd, late_mean_p_in, load_json, log, markdown_table, read_run, run, run_sweep, save_json,
                     sweep_rows)                      # (puts the repository root on sys.path)
import matplotlib
matplotlib.use("Agg")
from matplotlib.figure import Figure  # noqa: E402  (after choosing the backend)

from hmpnm_petsc.io.plots import deformed_nodes, default_magnification  # noqa: E402
from hmpnm_petsc.io.runfile import summary  # noqa: E402

CASES = {   # name: label
    "reference": "soft, E* = 50 kPa (reference)",
    "stiff": "stiff, E* = 5 MPa",
    "rigid": "rigid lattice",
    "low_ift": "low IFT, 10 mN/m",
    "viscosity_0.01mPas": "mu_in = 0.01 mPa s",
    "viscosity_0.1mPas": "mu_in = 0.1 mPa s",
    "viscosity_1mPas": "mu_in = 1 mPa s",
    "viscosity_10mPas": "mu_in = 10 mPa s",
    "single_phase": "single phase, 13 mPa s",
    "fracturing_onset": "sigma0 = 250 Pa",
}
SWEEP = ["viscosity_0.01mPas", "viscosity_0.1mPas", "viscosity_1mPas", "viscosity_10mPas"]
SWEEP_SEEDS = (2, 3)       # the seeds besides seed 1, whose runs the figures show
DPI = 90


SEEDS = (1, 2, 3)           # one network's percolation is a noisy single event: means over seeds


def run_cases(out, np_, reuse):
    """All cases x seeds as one hmpnm sweep; returns {(case, seed): run directory}."""
    directory = os.path.join(out, "sweep")
    if not reuse:
        shutil.rmtree(directory, ignore_errors=True)
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "paper_sweep.toml")
    bases = ", ".join(f'"{os.path.join(ROOT, "runs", c + ".toml")}"' for c in CASES)
    with open(path, "w") as fh:
        fh.write(f"# written by scripts/reproduce_paper.py\nbase = [{bases}]\nranks_per_case = 1\n"
                 f"seeds = [{', '.join(map(str, SEEDS))}]\n[set]\n\"output.progress_seconds\" = 0\n")
    t0 = time.perf_counter()
    proc = run_sweep(path, directory, np_, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"the sweep failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    log(f"sweep of {len(CASES) * len(SEEDS)} cases: {time.perf_counter() - t0:.0f} s")
    return {(r["base"], int(r["lattice.seed"])): os.path.join(directory, r["directory"]) for r in sweep_rows(directory)}


def load(directory):
    """(series, final fields, initial fields, runfile.summary) of a run."""
    r = read_run(directory, fields=("final", "initial"))
    return r["series"], r["final"], r["initial"], summary(directory)


# ------------------------------------------------------------------ axes-level drawing
def draw_map(ax, S, disp, a, magnify, title):
    from matplotlib.collections import LineCollection
    n = S.shape[0]
    L = 2 * a * n * 1e3
    im = ax.imshow(S, origin="lower", extent=(0, L, 0, L), cmap="Blues", vmin=0, vmax=1.25,
                   interpolation="nearest")
    X, Y = deformed_nodes(disp, a, magnify)
    X, Y = X * 1e3, Y * 1e3
    lines = [np.column_stack([X[j], Y[j]]) for j in range(n + 1)] + \
            [np.column_stack([X[:, i], Y[:, i]]) for i in range(n + 1)]
    ax.add_collection(LineCollection(lines, colors="0.2", linewidths=0.3))
    ax.set_xlim(-2, L + 2)
    ax.set_ylim(-2, L + 2)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=7)
    return im


def pore_aperture_change(f, f0):
    """Relative aperture change of the throats, averaged onto pores (N, N), for a map."""
    dx = (f["aperture_x"] - f0["aperture_x"]) / f0["aperture_x"]
    dy = (f["aperture_y"] - f0["aperture_y"]) / f0["aperture_y"]
    n = dx.shape[0]
    acc, cnt = np.zeros((n, n)), np.zeros((n, n))
    for sl_a, sl_b, d in (((slice(None), slice(0, -1)), (slice(None), slice(1, None)), dx),
                          ((slice(0, -1), slice(None)), (slice(1, None), slice(None)), dy)):
        acc[sl_a] += d
        acc[sl_b] += d
        cnt[sl_a] += 1
        cnt[sl_b] += 1
    return acc / cnt


def pressure_panel(ax, runs, names, q=1e-6):
    for name in names:
        s = runs[name][0]
        ax.plot(q * s["time"] * 1e6, s["p_in"], lw=0.9, label=CASES[name])
    ax.set_xlabel("injected volume [cm^3]", fontsize=8)
    ax.set_ylabel("P_in [Pa]", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7)


def figure_pair(runs, names, path, suptitle):
    """Saturation + deformed lattice for each case (common magnification), aperture change of the
    first, and P_in curves: the layout of the paper's Figs. 5 and 6."""
    a = 1e-3
    mag = default_magnification(runs[names[0]][1]["displacement"], a)
    fig = Figure(figsize=(10, 6.4), dpi=DPI, layout="constrained")
    axs = fig.subplots(2, 2)
    for ax, name in zip(axs[0], names):
        s, f, _, _ = runs[name]
        draw_map(ax, f["saturation"], f["displacement"], a, mag,
                 f"{CASES[name]}: S at percolation {s['saturation'][-1]:.3f} (grains x{mag:g})")
    s, f, f0, _ = runs[names[0]]
    change = pore_aperture_change(f, f0)
    lim = np.abs(change).max()
    im = axs[1, 0].imshow(change, origin="lower", cmap="RdBu_r", vmin=-lim, vmax=lim,
                          extent=(0, 2e3 * a * change.shape[0],) * 2)
    axs[1, 0].set_title(f"{CASES[names[0]]}: relative aperture change", fontsize=8)
    axs[1, 0].tick_params(labelsize=7)
    fig.colorbar(im, ax=axs[1, 0], shrink=0.8)
    pressure_panel(axs[1, 1], runs, names + (["rigid"] if "rigid" in runs and names[0] == "reference"
                                             and "stiff" in names else []))
    fig.suptitle(suptitle, fontsize=10)
    fig.savefig(path, dpi=DPI)


def figure_sweep(runs, path):
    a = 1e-3
    fig = Figure(figsize=(12, 6), dpi=DPI, layout="constrained")
    axs = fig.subplots(2, 4)
    mag = default_magnification(runs["viscosity_10mPas"][1]["displacement"], a)
    for ax, name in zip(axs[0], SWEEP):
        s, f, _, _ = runs[name]
        draw_map(ax, f["saturation"], f["displacement"], a, mag,
                 f"{CASES[name]}: S = {s['saturation'][-1]:.3f} (grains x{mag:g})")
    M = [runs[n][3]["config"]["fluids"]["mu_in"] / runs[n][3]["config"]["fluids"]["mu_def"] for n in SWEEP]
    ax = axs[1, 0]
    ax.semilogx(M, [runs[n][0]["saturation"][-1] for n in SWEEP], "o-")
    ax.set_xlabel("M = mu_in / mu_def", fontsize=8)
    ax.set_ylabel("saturation at percolation", fontsize=8)
    ax = axs[1, 1]
    ax.semilogx(M, [runs[n][0]["max_displacement"][-1] * 1e3 for n in SWEEP], "s-")
    ax.set_xlabel("M", fontsize=8)
    ax.set_ylabel("max displacement [mm]", fontsize=8)
    ax = axs[1, 2]
    ax.semilogx(M, [runs[n][0]["p_in"][-1] for n in SWEEP], "^-")
    ax.set_xlabel("M", fontsize=8)
    ax.set_ylabel("final P_in [Pa]", fontsize=8)
    pressure_panel(axs[1, 3], runs, SWEEP)
    for ax in axs[1]:
        ax.tick_params(labelsize=7)
    fig.suptitle("Fig. 7: viscosity sweep (M = 0.01 ... 10)", fontsize=10)
    fig.savefig(path, dpi=DPI)


def figure_single_phase(runs, path):
    fig = Figure(figsize=(10, 4.2), dpi=DPI, layout="constrained")
    axs = fig.subplots(1, 2)
    lim = max(np.hypot(*np.moveaxis(runs[n][1]["displacement"], -1, 0)).max() for n in ("reference", "single_phase"))
    for ax, name in zip(axs, ("reference", "single_phase")):
        u = runs[name][1]["displacement"]
        im = ax.imshow(np.hypot(u[..., 0], u[..., 1]) * 1e3, origin="lower", vmin=0, vmax=lim * 1e3,
                       cmap="magma", extent=(0, 2 * (u.shape[0] - 1),) * 2)
        ax.set_title(f"{CASES[name]}: |u| [mm] at percolation", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.colorbar(im, ax=axs, shrink=0.8)
    fig.savefig(path, dpi=DPI)


# ------------------------------------------------------------------ measuring (from the runs)
SUMMARY_KEYS = ("steps", "time", "saturation", "p_in_final", "p_in_max", "max_displacement", "max_aperture_change",
                "max_open_contacts", "wall_time")      # of runfile.summary, as the tables show them (SI units)


def ring_nonuniformity(u):
    """Largest over mean displacement magnitude on the ring of nodes 3 to 6 grain spacings from the
    lattice centre: 1 for a perfectly radial response, larger for fingered loading."""
    n = u.shape[0] - 1
    J, I = np.mgrid[0:n + 1, 0:n + 1]
    r = np.hypot(I - n / 2, J - n / 2)
    m = np.hypot(u[..., 0], u[..., 1])[(r >= 3) & (r <= 6)]
    return m.max() / m.mean()


def summary_of(run) -> dict:
    return {k: run[3][k] for k in SUMMARY_KEYS}


def measure_2d(runs, seeds) -> dict:
    """Every number of the 2D part of docs/results.md: ``summaries`` {case: [seed 1, 2, 3]} and
    the trends' measures (ratios are dimensionless, pressures in Pa, displacements in m)."""
    ref, stiff, rigid, low = (runs[k] for k in ("reference", "stiff", "rigid", "low_ift"))
    common = min(len(stiff[0]["p_in"]), len(rigid[0]["p_in"]))
    sat_all = np.array([[runs[n][0]["saturation"][-1]] + [seeds[(n, k)][0]["saturation"][-1] for k in SWEEP_SEEDS]
                        for n in SWEEP])
    sat_mean = sat_all.mean(axis=1)
    fo = runs["fracturing_onset"]
    return {
        "summaries": {c: [summary_of(runs[c])] + [summary_of(seeds[(c, k)]) for k in SWEEP_SEEDS] for c in CASES},
        "first_diff": float(abs(ref[0]["p_in"][0] / stiff[0]["p_in"][0] - 1)),      # P_in of the first step
        "late_ratio": late_mean_p_in(ref[0]) / late_mean_p_in(stiff[0]),
        "ift_first": float(low[0]["p_in"][0] / ref[0]["p_in"][0]),
        "sats": [float(runs[n][0]["saturation"][-1]) for n in SWEEP],
        "pins": [late_mean_p_in(runs[n][0]) for n in SWEEP],
        "sat_mean": sat_mean.tolist(), "sat_min": sat_all.min(axis=1).tolist(), "sat_max": sat_all.max(axis=1).tolist(),
        "jump": int(np.argmax(np.diff(sat_mean))),           # the largest step of the mean saturation
        "stiff_rigid": float(np.abs(stiff[0]["p_in"][:common] / rigid[0]["p_in"][:common] - 1).max()),
        "nonu_two": float(ring_nonuniformity(ref[1]["displacement"])),
        "nonu_one": float(ring_nonuniformity(runs["single_phase"][1]["displacement"])),
        "fo_late": late_mean_p_in(fo[0]) / late_mean_p_in(stiff[0]),
    }


# ------------------------------------------------------------------ checking
def verdict(ok):
    return "**holds**" if ok else "**does not hold**"


def trend_checks(m: dict) -> dict:
    """The verdicts of docs/model.md section 11's trends, from the measurements: {name: bool}."""
    first = {c: v[0] for c, v in m["summaries"].items()}         # seed 1, the runs the figures show
    umax = {c: v["max_displacement"] for c, v in first.items()}
    sat_mean, disps = m["sat_mean"], [umax[n] for n in SWEEP]
    return {
        "first_step": m["first_diff"] < 1e-6,
        "pore_opening": m["late_ratio"] < 0.98,
        "same_pattern": abs(first["reference"]["saturation"] - first["stiff"]["saturation"]) < 0.05,
        "soft_moves": umax["reference"] / umax["stiff"] > 10,
        "ift_first": m["ift_first"] < 0.7,
        "ift_disp": umax["low_ift"] / umax["reference"] < 1,
        "sat_increases": all(b > a for a, b in zip(sat_mean, sat_mean[1:])),
        "pin_increases": m["pins"][-1] > m["pins"][0],
        "single_phase_less": umax["single_phase"] < umax["reference"],
        "single_phase_uniform": m["nonu_one"] < m["nonu_two"],
        "disps": disps,
    }


# ------------------------------------------------------------------ the document (from the measurements)
def summary_tables(m: dict) -> str:
    """The summary of every case (seed 1) and the mean and standard deviation over the seeds."""
    rows, mean_rows = [], []
    for name, label in CASES.items():
        every = m["summaries"][name]
        sm = every[0]
        rows.append([label, sm["steps"], f"{sm['time']:.4g}", f"{sm['saturation']:.3f}", f"{sm['p_in_final']:.1f}",
                     f"{sm['p_in_max']:.1f}", f"{sm['max_displacement'] * 1e6:.1f}",
                     f"{sm['max_aperture_change'] * 1e6:.2f}", sm["max_open_contacts"], f"{sm['wall_time']:.1f}"])

        def ms(key, scale=1.0, fmt=".3f"):
            v = np.array([e[key] for e in every], dtype=float) * scale
            return f"{v.mean():{fmt}} +- {v.std(ddof=1):{fmt}}"
        mean_rows.append([label, ms("steps", fmt=".0f"), ms("time", fmt=".3f"), ms("saturation"),
                          ms("p_in_final", fmt=".1f"), ms("max_displacement", 1e6, ".1f")])
    table = markdown_table(SUMMARY_HEAD, rows)
    means = markdown_table(["case", "steps", "percolation time [s]", "saturation at percolation", "final P_in [Pa]",
                            "max displacement [um]"], mean_rows)
    return f"""## Summary of all cases
{chr(10).join(table)}

Mean and standard deviation over seeds {', '.join(map(str, (1, *SWEEP_SEEDS)))} (three networks of the same statistics):

{chr(10).join(means)}
"""


SUMMARY_HEAD = ["case", "steps", "percolation time [s]", "saturation at percolation", "final P_in [Pa]", "max P_in [Pa]",
                "max displacement [um]", "max aperture change [um]", "max open contacts", "wall time [s]"]


def render_results(m: dict) -> str:
    """docs/results.md from the measurements: the 2D part, then the 3D section."""
    took = (f"{m['wall'] / 60:.1f} minutes: one `hmpnm sweep` of {len(CASES) * (1 + len(SWEEP_SEEDS))} cases on "
            f"{m['np']} ranks of the development machine, one rank per case" if not m["reused"]
            else f"continuing an earlier sweep; {m['wall'] / 60:.1f} minutes for the rest")
    head = f"""# Results: the paper's numerical study, reproduced

Generated by `python scripts/reproduce_paper.py --np {m['np']}` ({took}); every number below is computed by that script from the runs, and the verdicts
follow from them. Lattice 50 x 50, a = 1 mm, q = 1e-6 m^3/s, lambda = 0.3, figures and first table from seed 1 (runs/*.toml); the
model is docs/model.md. Maps: the state at percolation (the first full outlet pore). "Largest
displacement" is the largest grain displacement over the whole run (series `max_displacement`).

"""
    c = trend_checks(m)
    return (head + summary_tables(m) + fig5_section(m, c) + fig6_section(m, c) + fig7_section(m, c)
            + other_sections(m, c) + section_3d(m["3d"], m))


def fig5_section(m: dict, c: dict) -> str:
    first = {k: v[0] for k, v in m["summaries"].items()}
    ref, stiff = first["reference"], first["stiff"]
    return f"""
## Fig. 5: soft against stiff grains
![soft vs stiff](figures/fig5_soft_stiff.png)

Trend 1 (docs/model.md section 11): the same radial invasion pattern, the same inlet pressure at first and a
lower one later in the soft medium, large deformation only in the soft medium.
- First step: P_in differs by {m['first_diff']:.1e} (relative) between soft and stiff: the mechanics acts after
  the first pressure solve, so they agree exactly. {verdict(c['first_step'])}.
- Second half of the injection: the mean P_in of the soft medium is {100 * (1 - m['late_ratio']):.1f} % below the
  stiff one (the specification's serial check: about 4.5 %). The pore-opening effect {verdict(c['pore_opening'])}.
- Saturation at percolation: {ref['saturation']:.3f} (soft) and {stiff['saturation']:.3f}
  (stiff): nearly the same pattern, {verdict(c['same_pattern'])}.
- Largest displacement: {ref['max_displacement'] / stiff['max_displacement']:.0f} times larger in the soft medium. {verdict(c['soft_moves'])}.
- Trend 4 (E* -> infinity is the rigid network): the stiff medium's P_in stays within
  {100 * m['stiff_rigid']:.2f} % of the rigid lattice's over the common steps.
"""


def fig6_section(m: dict, c: dict) -> str:
    first = {k: v[0] for k, v in m["summaries"].items()}
    ref, low = first["reference"], first["low_ift"]
    return f"""
## Fig. 6: interfacial tension 45 against 10 mN/m
![IFT](figures/fig6_ift.png)

Trend 2: the inlet pressure is lower from the very start, the deformation smaller.
- First step: P_in at 10 mN/m is {m['ift_first']:.2f} of that at 45 mN/m (specification: about half).
  {verdict(c['ift_first'])}.
- Largest displacement: {low['max_displacement'] / ref['max_displacement']:.2f} of the reference. {verdict(c['ift_disp'])}.
- Pattern: saturation at percolation {low['saturation']:.3f} against {ref['saturation']:.3f}. The
  paper says the pattern barely changes; under this model the lower capillary disorder stabilises the
  front (the specification expects about 0.6 against 0.5). This is a difference from the paper.
"""


def fig7_section(m: dict, c: dict) -> str:
    sat_mean, jump, disps, pins = m["sat_mean"], m["jump"], c["disps"], m["pins"]
    Ms = ["0.01", "0.1", "1", "10"]
    return f"""
## Fig. 7: viscosity sweep
![viscosity sweep](figures/fig7_viscosity.png)

Trend 3: from narrow viscous fingers (M = 0.01) to stable displacement (M = 10).
- Saturation at percolation (seed 1, shown): {', '.join(f'{v:.3f}' for v in m['sats'])} for M = 0.01, 0.1, 1, 10.
  Mean over seeds 1, {', '.join(map(str, SWEEP_SEEDS))}: {', '.join(f'{v:.3f}' for v in sat_mean)} (ranges
  {', '.join(f'{lo:.3f}-{hi:.3f}' for lo, hi in zip(m['sat_min'], m['sat_max']))}). Increasing with M
  (mean over seeds): {verdict(c['sat_increases'])}; the largest step of the mean
  is between M = {Ms[jump]} and M = {Ms[jump + 1]} ({sat_mean[jump]:.3f} -> {sat_mean[jump + 1]:.3f}); the paper reports
  a marked change near M = 1 (mu_in = mu_def).
- Mean P_in in the second half: {', '.join(f'{v:.0f}' for v in pins)} Pa: higher for stable displacement,
  {verdict(c['pin_increases'])}.
- Largest displacement: {', '.join(f'{v * 1e6:.0f}' for v in disps)} um. The paper reports little deformation at
  low mu_in; here it is {disps[0] / disps[-1]:.2f} of the M = 10 value: the capillary jump at the front loads the
  grains whatever the viscosity (docs/model.md section 11), so this part of the trend is a difference from
  the paper at q = 1e-6 (see runs/rate10x.toml for the regime where the viscous drop dominates).
"""


def other_sections(m: dict, c: dict) -> str:
    """The single-phase injection and the fracturing onset."""
    first = {k: v[0] for k, v in m["summaries"].items()}
    return f"""
## Single-phase injection
![single phase](figures/fig_single_phase.png)

The experiments' single-phase injection (one fluid, 13 mPa s, no interface) deforms the grains less
and more uniformly than the two-phase reference:
- largest displacement over the run {first['single_phase']['max_displacement'] * 1e6:.0f} um against {first['reference']['max_displacement'] * 1e6:.0f} um
  {verdict(c['single_phase_less'])};
- non-uniformity (largest over mean |u| on the ring 3-6 grain spacings from the centre):
  {m['nonu_one']:.2f} against {m['nonu_two']:.2f} (1 would be perfectly radial) {verdict(c['single_phase_uniform'])}.

## Fracturing onset
At sigma0 = 250 Pa (E* = 50 kPa) up to {first['fracturing_onset']['max_open_contacts']} contacts open around the inlet, the onset of
fluid-driven fracturing; the mean P_in in the second half is {100 * (1 - m['fo_late']):.1f} % below the stiff medium's
(specification: 8-16 % with a few open contacts).
"""


# ------------------------------------------------------------------ the cubic lattice (docs/model.md 13)
CASES_3D = {   # name: (label, --set overrides on runs/reference_3d.toml)
    "soft": ("soft, E* = 50 kPa", []),
    "stiff": ("stiff, E* = 5 MPa", ["mechanics.modulus=5e6"]),
    "rigid": ("rigid lattice", ["mechanics.enabled=false"]),
}


def run_3d(out, np_, n, reuse):
    """Soft, stiff and rigid runs of runs/reference_3d.toml at N^3, one after the other on np_ ranks
    (batched step); returns {name: run directory} and the seconds they took."""
    dirs, t0 = {}, time.perf_counter()
    for name, (_, sets) in CASES_3D.items():
        directory = os.path.join(out, "3d", f"{name}_n{n}")
        dirs[name] = directory
        if reuse and os.path.exists(os.path.join(directory, "run.h5")) and summary(directory)["percolated"]:
            continue
        cmd = cli_cmd(np_, "run", os.path.join(ROOT, "runs", "reference_3d.toml"), "--output", directory,
                      "--overwrite", "--set", f"lattice.n={n}", "--set", "run.step_rule=batched",
                      "--set", "output.progress_seconds=0", "--set", "output.every=0")
        for item in sets:
            cmd += ["--set", item]
        proc = run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.exit(f"the 3D run {name} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return dirs, time.perf_counter() - t0


def figure_3d(runs3, path):
    """P_in against injected volume of the three 3D cases, and the z = N/2 mid-plane of saturation
    and |u| of the soft one (at percolation)."""
    fig = Figure(figsize=(11, 3.6), dpi=DPI, layout="constrained")
    axes = fig.subplots(1, 3)
    for name, (label, _) in CASES_3D.items():
        s = runs3[name][0]
        axes[0].plot(1e-6 * s["time"] * 1e6, s["p_in"], lw=0.9, label=label)
    axes[0].set_xlabel("injected volume [cm^3]", fontsize=8)
    axes[0].set_ylabel("P_in [Pa]", fontsize=8)
    axes[0].legend(fontsize=7)
    axes[0].tick_params(labelsize=7)
    f = runs3["soft"][1]
    n = f["saturation"].shape[0]
    L = 2e-3 * n * 1e3
    im = axes[1].imshow(f["saturation"][n // 2], origin="lower", extent=(0, L, 0, L), cmap="Blues", vmin=0, vmax=1)
    axes[1].set_title("soft: saturation, z = N/2", fontsize=8)
    fig.colorbar(im, ax=axes[1], shrink=0.8)
    u = np.sqrt((f["displacement"][n // 2] ** 2).sum(axis=-1)) * 1e6
    im = axes[2].imshow(u, origin="lower", extent=(-1, L + 1, -1, L + 1), cmap="viridis")
    axes[2].set_title("soft: |u| [um], z = N/2", fontsize=8)
    fig.colorbar(im, ax=axes[2], shrink=0.8)
    for ax in axes[1:]:
        ax.set_xlabel("x [mm]", fontsize=8)
        ax.set_ylabel("y [mm]", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.savefig(path, dpi=DPI)


def measure_3d(runs3, n, np_, wall) -> dict:
    """The 3D section's numbers: each case's summary, its first and late mean P_in [Pa]."""
    return {"n": n, "np": np_, "wall": wall, "summaries": {k: summary_of(v) for k, v in runs3.items()},
            "first": {k: float(v[0]["p_in"][0]) for k, v in runs3.items()},
            "late": {k: late_mean_p_in(v[0]) for k, v in runs3.items()}}


def section_3d(m3: dict, m2: dict) -> str:
    """The 3D section, against the 2D reference (seed 1) of ``m2``."""
    sm, first, late, n = m3["summaries"], m3["first"], m3["late"], m3["n"]
    rows = [[CASES_3D[k][0], m["steps"], f"{m['time']:.4g}", f"{m['saturation']:.3f}", f"{m['p_in_final']:.1f}",
             f"{m['p_in_max']:.1f}", f"{m['max_displacement'] * 1e6:.1f}", f"{m['max_aperture_change'] * 1e6:.2f}",
             m["max_open_contacts"], f"{m['wall_time']:.0f}"] for k, m in sm.items()]
    s2 = m2["summaries"]["reference"][0]["saturation"]
    s3 = sm["soft"]["saturation"]
    umax2 = m2["summaries"]["reference"][0]["max_displacement"]
    return f"""
## The cubic lattice: soft, stiff and rigid in 3D
![3D](figures/fig_3d.png)

The reference physics on the cubic lattice of docs/model.md section 13 (runs/reference_3d.toml at
N = {n}: {n ** 3} pores, {(n + 1) ** 3} grains; batched step; seed 1), each case on {m3['np']} ranks, {m3['wall'] / 60:.1f} minutes for the three.

{chr(10).join(markdown_table(SUMMARY_HEAD, rows))}

- Saturation at percolation: {s3:.3f} in 3D against {s2:.3f} on the 50 x 50 square lattice, {s3 / s2:.2f} times
  the 2D value: in 3D the invading fluid finds many more paths around a narrow throat (6 neighbours per
  pore, and a defending cluster is trapped only when it is enclosed on all sides), so the front
  reaches the outlet shell while filling a much smaller share of the pores; the pattern is
  fingered and fills the lattice far less densely.
- Soft against stiff: the first P_in {first['soft']:.1f} against {first['stiff']:.1f} Pa (the same network at
  first, {verdict(abs(first['soft'] / first['stiff'] - 1) < 0.05)}); mean P_in in the second half {late['soft']:.1f} against
  {late['stiff']:.1f} Pa (lower for soft grains, whose throats open under the pressure:
  {verdict(late['soft'] < late['stiff'])}); stiff against rigid: {late['stiff']:.1f} against {late['rigid']:.1f} Pa.
- Largest displacement {sm['soft']['max_displacement'] * 1e6:.1f} um (soft) and {sm['stiff']['max_displacement'] * 1e6:.2f} um
  (stiff), against {umax2 * 1e6:.1f} um for the 2D reference; soft grains move more than ten times as
  far as stiff ones, as in 2D: {verdict(sm['soft']['max_displacement'] > 10 * sm['stiff']['max_displacement'])}.
"""


def draw_figures(runs, runs3, fig_dir: str) -> None:
    """docs/figures/*.png of the paper's arrangement (seed 1) and of the 3D cases."""
    os.makedirs(fig_dir, exist_ok=True)
    figure_pair(runs, ["reference", "stiff"], os.path.join(fig_dir, "fig5_soft_stiff.png"),
                "Fig. 5: soft (50 kPa) against stiff (5 MPa) grains, at percolation")
    figure_pair(runs, ["reference", "low_ift"], os.path.join(fig_dir, "fig6_ift.png"),
                "Fig. 6: interfacial tension 45 against 10 mN/m, at percolation")
    figure_sweep(runs, os.path.join(fig_dir, "fig7_viscosity.png"))
    figure_single_phase(runs, os.path.join(fig_dir, "fig_single_phase.png"))
    figure_3d(runs3, os.path.join(fig_dir, "fig_3d.png"))


def write_results(m: dict, path: str) -> None:
    """Write docs/results.md (``path``) from the measurements."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        fh.write(render_results(m))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--np", type=int, default=2, help="MPI ranks per run (default 2)")
    p.add_argument("--out", default=os.path.join(ROOT, "out", "paper"), help="run directories")
    p.add_argument("--reuse", action="store_true", help="keep runs that already finished")
    p.add_argument("--n3d", type=int, default=48, help="pores per side of the 3D cases (default 48)")
    p.add_argument("--doc", default=os.path.join(ROOT, "docs", "results.md"),
                   help="the document (its figures go to figures/ beside it)")
    p.add_argument("--from-json", metavar="FILE",
                   help="write the document from saved measurements (OUT/results.json): no runs, no figures")
    args = p.parse_args()
    if args.from_json:
        write_results(load_json(args.from_json), args.doc)
        return
    t0 = time.perf_counter()
    dirs = run_cases(args.out, args.np, args.reuse)
    runs = {c: load(dirs[(c, 1)]) for c in CASES}
    seeds = {(c, k): load(dirs[(c, k)]) for c in CASES for k in SWEEP_SEEDS}
    dirs3, wall3 = run_3d(args.out, args.np, args.n3d, args.reuse)
    runs3 = {c: load(d) for c, d in dirs3.items()}
    draw_figures(runs, runs3, os.path.join(os.path.dirname(args.doc), "figures"))
    m = {**measure_2d(runs, seeds), "np": args.np, "reused": args.reuse, "wall": time.perf_counter() - t0,
         "3d": measure_3d(runs3, args.n3d, args.np, wall3)}
    save_json(os.path.join(args.out, "results.json"), m)
    write_results(m, args.doc)
    log(f"wrote {args.doc} and its figures in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
