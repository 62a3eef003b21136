"""Section 2 of docs/phase-diagram.md: the fingering-to-fracturing map of the deformable medium
(docs/model.md section 14, "The map"), measured from the sweeps that scripts/phase_diagram.py runs:
``deformable_map`` (sigma0 x E* x kappa x seeds at N = 64), ``deformable_rigid`` (the same seeds on
the rigid lattice), ``stiff_medium`` (the same invader into a 5 MPa medium: the seed's Fig. 2b) and
``fracturing_corner`` (the softest cells again at N = 128).

Per run, from its run.h5: the saturation at percolation, the mean P_in over the second half of the
injection (``late_mean_p_in``) against sigma0 and against the rigid lattice of the same seed, the
order parameters of the contacts at the end (``patterns.opening_measures``: open contacts, their
largest connected cluster and its extent, the localisation of the opening), how compact the
invaded pattern is, and the Newton iterations per step.
"""
from __future__ import annotations

import os

import numpy as np

from _common import late_mean_p_in, markdown_table, pyplot, read_run
from hmpnm_petsc.core.config import Config
from hmpnm_petsc.physics.contact import initial_contraction
from hmpnm_petsc.physics.patterns import opening_measures

A, SIGMA = 1.0e-3, 0.045
P_C = 4 * SIGMA / A          # entry pressure of a throat of the mean radius a/2 [Pa]
FRACTURED = 0.5              # a run "fractures" when its largest open cluster reaches this far (of N a)


def compactness(saturation: np.ndarray) -> float:
    """The invaded share of the disk that the invaded pores reach: the pores (S > 1/2) over the
    pores within the largest distance of one from the lattice centre; 1 for a radial front."""
    n = saturation.shape[0]
    inv = saturation > 0.5
    c = np.arange(n) + 0.5 - n / 2.0
    r = np.hypot(*np.meshgrid(c, c, indexing="ij"))
    reach = r[inv].max() if inv.any() else 0.0
    inside = r <= reach
    return float(inv.sum() / inside.sum()) if inside.any() else 0.0


def run_entry(directory: str, row: dict) -> dict:
    """One run of a sweep: its cell, and the measures when it finished."""
    get = lambda key, default: float(row.get(key) or default)
    entry = {"sigma0": get("mechanics.confining_stress", 0), "E": get("mechanics.modulus", 0),
             "kappa": get("mechanics.shear_ratio", 0), "seed": int(row["lattice.seed"]), "status": row["status"]}
    if row["status"] != "finished" or not os.path.exists(os.path.join(directory, "run.h5")):
        return entry
    run = read_run(directory, fields=("final",))
    text = run["attrs"]["config"]
    cfg = Config.from_toml(text.decode() if isinstance(text, bytes) else text)
    series, final, m = run["series"], run["final"], cfg.mechanics
    # A key a sweep sets for all its cases (the stiff medium's E*, the corner's) is no column of its
    # summary: the run's own configuration says it.
    entry.update(sigma0=m.confining_stress, E=m.modulus, kappa=m.shear_ratio)
    h0 = m.h0 if m.h0 > 0 else initial_contraction(m.confining_stress, m.modulus, cfg.a, 2 * cfg.a, cfg.t)
    measures = opening_measures(final["contraction_x"], final["contraction_y"], h0, 2 * cfg.a)
    late = late_mean_p_in(series)
    its = series["mech_iterations"]
    entry.update(n=cfg.lattice.n, sat=float(series["saturation"][-1]), late=late, p_in=late / m.confining_stress,
                 max_open=int(series["n_open_contacts"].max()), compact=compactness(final["saturation"]),
                 newton=float(its.mean()), newton_max=int(its.max()), steps=int(len(its)), dir=directory, **measures)
    return entry


def measure(sweeps: dict) -> dict:
    """Every number of section 2, from the sweeps (name -> (directory, rows))."""
    out = {}
    for name in ("deformable_map", "stiff_medium", "fracturing_corner"):
        if name in sweeps:
            base, rows = sweeps[name]
            out[name] = [run_entry(os.path.join(base, r["directory"]), r) for r in rows]
    base, rows = sweeps.get("deformable_rigid", ("", []))
    out["rigid_late"] = {int(r["lattice.seed"]): late_mean_p_in(read_run(os.path.join(base, r["directory"]))["series"])
                         for r in rows if r["status"] == "finished"}
    return out


# ------------------------------------------------------------------ the numbers per cell
def cells(entries: list[dict]) -> dict:
    """(kappa, E*, sigma0) -> the runs of that cell."""
    out = {}
    for e in entries:
        out.setdefault((e["kappa"], e["E"], e["sigma0"]), []).append(e)
    return out


def _mean(runs, key):
    values = [r[key] for r in runs if key in r]
    return float(np.mean(values)) if values else float("nan")


def cell_rows(entries: list[dict], rigid_late: dict) -> list[list[str]]:
    rows = []
    for (kappa, E, s0), runs in sorted(cells(entries).items(), key=lambda kv: (kv[0][0], kv[0][1], -kv[0][2])):
        ok = [r for r in runs if "sat" in r]
        drops = [1 - r["late"] / rigid_late[r["seed"]] for r in ok if r["seed"] in rigid_late]
        if not ok:
            rows.append([f"{kappa:g}", f"{E:.0e}", f"{s0:.0f}", f"{P_C / s0:.2f}", f"0/{len(runs)}"] + ["-"] * 8)
            continue
        rows.append([f"{kappa:g}", f"{E:.0e}", f"{s0:.0f}", f"{P_C / s0:.2f}", f"{len(ok)}/{len(runs)}",
                     f"{_mean(ok, 'p_in'):.2f}", f"{_mean(ok, 'sat'):.3f}", f"{_mean(ok, 'open'):.0f}",
                     f"{_mean(ok, 'cluster'):.0f} / {_mean(ok, 'extent'):.2f}", f"{_mean(ok, 'localisation'):.2f}",
                     f"{_mean(ok, 'compact'):.2f}", f"{100 * float(np.mean(drops)):.1f} %" if drops else "-",
                     f"{_mean(ok, 'newton'):.1f} ({max(r['newton_max'] for r in ok)})"])
    return rows


HEADER = ["kappa", "E* [Pa]", "sigma0 [Pa]", "P_c / sigma0", "finished", "P_in / sigma0", "saturation",
          "open contacts", "largest open cluster / extent", "localisation", "compactness", "P_in drop vs rigid",
          "Newton per step (max)"]


def crossover(entries: list[dict]) -> list[str]:
    """Where each (kappa, E*) line of the map starts to fracture: the largest sigma0 whose runs all
    have an open cluster reaching FRACTURED of the half-width, named by P_c / sigma0 and P_in / sigma0."""
    lines = []
    by_line = {}
    for (kappa, E, s0), runs in cells(entries).items():
        by_line.setdefault((kappa, E), []).append((s0, [r for r in runs if "sat" in r]))
    for (kappa, E), column in sorted(by_line.items()):
        column.sort(key=lambda c: -c[0])                     # stiff to soft
        first_open = next((s0 for s0, ok in column if ok and min(r["open"] for r in ok) > 0), None)
        frac = next(((s0, ok) for s0, ok in column if ok and min(r["extent"] for r in ok) >= FRACTURED), None)
        text = f"- kappa = {kappa:g}, E* = {E:.0e} Pa: "
        text += (f"contacts open from sigma0 = {first_open:.0f} Pa (P_c / sigma0 = {P_C / first_open:.2f}) down; "
                 if first_open else "no contact opens on the map; ")
        if frac:
            s0, ok = frac
            text += (f"an open cluster reaches {FRACTURED:g} of the half-width in every seed from sigma0 = {s0:.0f} Pa "
                     f"down, at P_c / sigma0 = {P_C / s0:.2f} and P_in / sigma0 = {_mean(ok, 'p_in'):.2f}.")
        else:
            text += "no run's open cluster reaches half-way to the boundary."
        lines.append(text)
    return lines


# ------------------------------------------------------------------ figures
def _contacts_overlay(ax, entry):
    """The saturation of a run's end, its open contacts drawn as short strokes (the largest
    cluster's are not told apart here: the table gives its size)."""
    final = read_run(entry["dir"], series=False, fields=("final",))["final"]
    ax.imshow(final["saturation"], origin="lower", cmap="Blues", vmin=0, vmax=1, extent=(0, entry["n"], 0, entry["n"]))
    jx, ix = np.nonzero(final["contraction_x"] <= 0)      # G(i,j)-G(i+1,j): a slit at x = i + 1/2 ... between grains
    jy, iy = np.nonzero(final["contraction_y"] <= 0)
    # Node (i, j) sits at the corner (i, j) of pore (i, j) in pore units.
    ax.plot(np.stack([ix + 0.5, ix + 0.5]), np.stack([jx - 0.5, jx + 0.5]), color="crimson", lw=0.8)
    ax.plot(np.stack([iy - 0.5, iy + 0.5]), np.stack([jy + 0.5, jy + 0.5]), color="crimson", lw=0.8)
    ax.set_xlim(0, entry["n"])
    ax.set_ylim(0, entry["n"])
    ax.set_xticks([])
    ax.set_yticks([])


def patterns_figure(entries: list[dict], path: str, E: float, seed: int) -> None:
    """Rows kappa, columns sigma0 (stiff to soft): the fluid and the open contacts, E*, one seed."""
    plt = pyplot()
    kappas = sorted({e["kappa"] for e in entries})
    sigmas = sorted({e["sigma0"] for e in entries}, reverse=True)
    fig, axes = plt.subplots(len(kappas), len(sigmas), figsize=(2.4 * len(sigmas), 2.6 * len(kappas)),
                             layout="constrained", squeeze=False)
    for r, kappa in enumerate(kappas):
        for c, s0 in enumerate(sigmas):
            ax = axes[r][c]
            pick = [e for e in entries if e["kappa"] == kappa and e["sigma0"] == s0 and e["E"] == E
                    and e["seed"] == seed and "sat" in e]
            if pick:
                _contacts_overlay(ax, pick[0])
            else:
                ax.set_axis_off()
            ax.set_title(f"kappa {kappa:g}, sigma0 {s0:.0f} Pa\nPc/sigma0 = {P_C / s0:.2f}", fontsize=7)
    fig.suptitle(f"invaded pores (blue) and open contacts (red), E* = {E:.0e} Pa, seed {seed}", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def order_figure(entries: list[dict], path: str) -> None:
    """Extent, localisation and P_in / sigma0 against P_c / sigma0, one line per (kappa, E*)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2), layout="constrained")
    for (kappa, E), style in zip([(k, e) for k in (0.0, 1.0) for e in (5e4, 5e5)], ("o-", "s-", "o--", "s--")):
        xs, ext, loc, pin = [], [], [], []
        for (k, e, s0), runs in sorted(cells(entries).items(), key=lambda kv: kv[0][2]):
            ok = [r for r in runs if "sat" in r]
            if k == kappa and e == E and ok:
                xs.append(P_C / s0)
                ext.append(_mean(ok, "extent"))
                loc.append(_mean(ok, "localisation"))
                pin.append(_mean(ok, "p_in"))
        for ax, ys in zip(axes, (ext, loc, pin)):
            ax.plot(xs, ys, style, ms=4, label=f"kappa {kappa:g}, E* {E:.0e} Pa")
    for ax, name in zip(axes, ("extent of the largest open cluster (of N a)", "localisation (top 5 % share)",
                               "P_in / sigma0 (second half)")):
        ax.set_xscale("log")
        ax.set_xlabel("P_c / sigma0")
        ax.set_title(name, fontsize=9)
    axes[2].set_yscale("log")
    axes[0].legend(fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figures(m: dict, figdir: str) -> None:
    entries = [e for e in m.get("deformable_map", [])]
    if any("sat" in e for e in entries):
        patterns_figure(entries, os.path.join(figdir, "phase_fracturing.png"), 5e4, 1)
        order_figure(entries, os.path.join(figdir, "phase_order.png"))
    both = [e for e in entries + m.get("stiff_medium", []) if "sat" in e and e["seed"] == 1 and e["sigma0"] == 50.0
            and e["kappa"] == 1.0 and e["E"] in (5e4, 5e6)]
    if len(both) == 2:
        fig2_figure(sorted(both, key=lambda e: e["E"]), os.path.join(figdir, "phase_fig2.png"))


def fig2_figure(pair: list[dict], path: str) -> None:
    """The soft and the stiff medium side by side: the fluid and the open contacts."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(6.5, 3.4), layout="constrained")
    for ax, e in zip(axes, pair):
        _contacts_overlay(ax, e)
        ax.set_title(f"E* = {e['E']:.0e} Pa: compactness {e['compact']:.2f},\nlocalisation {e['localisation']:.2f}, "
                     f"{e['open']} open contacts", fontsize=8)
    fig.suptitle("the seed's Fig. 2a/2b: a viscous invader (M = 10), sigma0 = 50 Pa, kappa = 1", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------ the section
def fig2_rows(m: dict) -> list[list[str]]:
    """The soft medium against the stiff one at the two softest confinements, per kappa."""
    rows = []
    everything = m.get("deformable_map", []) + m.get("stiff_medium", [])
    for (kappa, E, s0), runs in sorted(cells(everything).items(), key=lambda kv: (kv[0][0], kv[0][2], kv[0][1])):
        ok = [r for r in runs if "sat" in r]
        if s0 in {e["sigma0"] for e in m.get("stiff_medium", [])} and E in (5e4, 5e6) and ok:
            rows.append([f"{kappa:g}", f"{s0:.0f}", f"{E:.0e}", f"{len(ok)}", f"{_mean(ok, 'compact'):.2f}",
                         f"{_mean(ok, 'sat'):.3f}", f"{_mean(ok, 'open'):.0f}", f"{_mean(ok, 'extent'):.2f}",
                         f"{_mean(ok, 'localisation'):.2f}"])
    return rows


def section(m: dict, rel, n_def: int, seeds) -> list[str]:
    """Section 2 of docs/phase-diagram.md from the measurements alone."""
    entries = m.get("deformable_map", [])
    done = sum("sat" in e for e in entries)
    failed = [e for e in entries if e["status"] == "failed"]
    lines = [
        "## 2. The deformable medium: fingering against fracturing",
        "",
        f"Reference fluids (M = 10, sigma = 45 mN/m, q = 1e-6 m^3/s), N = {n_def}, seeds "
        f"{', '.join(map(str, seeds))}, over the confining stress sigma0, the contact modulus E* and the "
        "tangential stiffness kappa (docs/model.md 14: kappa = 0 is the paper's chains, kappa = 1 the isotropic "
        "plane). The ratio that orders the map is P_c / sigma0, with P_c = 4 sigma / a = "
        f"{P_C:.0f} Pa the entry pressure of a throat of the mean radius a/2; the viscous forcing is P_in / sigma0 "
        "(P_in: its mean over the second half of the injection). When the pressure at the front beats the "
        "confinement the fluid pushes the grains apart and contacts open: the onset of fluid-driven fracturing "
        "(Holtzman and Juanes, PRE 2010). The order parameters (docs/model.md 14, `opening_measures`), at "
        "percolation, as means over the seeds: the open contacts; the largest connected cluster of them (two "
        "open contacts are connected when they are sides of one pore, as along a crack) and its extent, the "
        "largest distance of one of its contacts from the inlet as a fraction of the half-width N a; the "
        "localisation, the share of the total opening sum max(0, h0 - h) that the 5 % most opened contacts "
        "carry (0.05 for a uniform opening); the compactness of the invaded pattern, the invaded share of the "
        "disk it reaches (1 for a radial front); the drop of P_in against the rigid lattice of the same seed.",
        "",
        f"{done} of {len(entries)} runs finished" + (f"; {len(failed)} failed (their messages are in "
                                                       "status.json)." if failed else "; none failed."),
        "",
    ]
    rigid_late = {int(k): v for k, v in m["rigid_late"].items()}     # seeds: strings once through JSON
    lines += markdown_table(HEADER, cell_rows(entries, rigid_late))
    lines += ["", f"![fluid and open contacts over sigma0]({rel('phase_fracturing.png')})", "",
              f"![order parameters against P_c / sigma0]({rel('phase_order.png')})", "",
              "Where each line of the map crosses over from fingering to fracturing:", ""]
    lines += crossover(entries) + [""]
    lines += ["### The seed's experiment: a viscous invader in a soft and in a stiff medium", "",
              "Fig. 2 of the paper: a viscous invader into a soft grain pack at low confinement gives an almost "
              "radial fluid pattern with severely localised, fracture-like deformation (2a), absent in a stiff "
              "medium (2b). Here: the same invader (M = 10) at the two lowest sigma0 into E* = 50 kPa and into "
              "E* = 5 MPa.", ""]
    lines += markdown_table(["kappa", "sigma0 [Pa]", "E* [Pa]", "runs", "compactness", "saturation",
                             "open contacts", "extent", "localisation"], fig2_rows(m))
    lines += ["", f"![soft against stiff]({rel('phase_fig2.png')})", ""]
    corner = m.get("fracturing_corner", [])
    if corner:
        lines += [f"### The fracturing corner at N = {corner[0].get('n', 128)}", ""]
        lines += markdown_table(HEADER, cell_rows(corner, {}))
        lines += [""]
    return lines
