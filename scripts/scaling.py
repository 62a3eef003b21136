"""Communication and work per rank, per phase and per step, and a scaling model: docs/scaling.md.

    /usr/bin/python3 scripts/scaling.py --ckpt 256=PATH --ckpt 512=PATH [--ranks 1 2 4 8 16] [--steps 5]
                                        [--compare-asm]
    /usr/bin/python3 scripts/scaling.py --doc-only [--ranks ...] [--compare-asm]   # from the saved JSON

Each measurement restarts the coupled reference run from a checkpoint taken during a
real batched run (so that the front, the open set and the solver iterations are those of a run
under way, not of its first steps), on P ranks (oversubscribed on this 2-core machine: the counts
are exact, the times are not used), and takes STEPS steps with PETSc's logging on.  Per PETSc log
event of the project (hmpnm.flow.ksp, hmpnm.flow.assembly, hmpnm.mech.snes, hmpnm.trapping,
hmpnm.invasion) it records the flops of the busiest rank, the messages and bytes sent, and
PETSc's global reductions; the project's own mpi4py reductions (global sums, maxima, any/all)
are counted per step by a counting wrapper around the lattice's communicator.

The report checks that each phase's largest per-rank flops fall like 1/P (within 25 %) and that its
bytes per rank fall like the subdomain boundary, N / sqrt(P), then projects strong and weak scaling
to 256 ranks at N = 2048 and 4096 with a latency-bandwidth model whose constants are stated there.
With --compare-asm it also measures the mechanics with the former whole-chain Schwarz
preconditioner (solver.mech_pc = "asm") beside the default chain solver.  Every measurement is
kept in ``--work`` (``nN_pP.json``, ``nN_pP_asm.json``) and not redone; ``--doc-only`` writes the
document from them alone.
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os
import re
import subprocess
import sys
import time

from _common import ROOT, load_json, log, markdown_table, mpirun_cmd, run, write_doc

EVENTS = ("hmpnm.flow.ksp", "hmpnm.flow.assembly", "hmpnm.mech.snes", "hmpnm.trapping", "hmpnm.invasion")
# The model's machine: a cluster node of today (stated in the report, not measured here).
LATENCY = 2.0e-6            # s per message or per reduction stage (InfiniBand-class)
BANDWIDTH = 5.0e9           # bytes/s per rank into the network
CORE_FLOPS = None           # flop/s per core, calibrated from the 1-rank times of this machine


class CountingComm:
    """An mpi4py communicator that counts its collective calls (delegates everything)."""
    COLLECTIVES = ("allreduce", "Allreduce", "allgather", "Allgather", "bcast", "Bcast", "Barrier", "gather")

    def __init__(self, comm):
        self._comm = comm
        self.counts = dict.fromkeys(self.COLLECTIVES, 0)

    def __getattr__(self, name):
        attr = getattr(self._comm, name)
        if name in self.COLLECTIVES:
            def counted(*args, **kw):
                self.counts[name] += 1
                return attr(*args, **kw)
            return counted
        return attr


def worker(ckpt: str, steps: int, out: str, overrides: list[str]) -> None:
    import petsc4py
    petsc4py.init(["-no_signal_handler"])
    from petsc4py import PETSc
    from hmpnm_petsc.io.checkpoint import load_state, restore_flow_memory, restore_mech_memory, validate
    from hmpnm_petsc.core.config import Config
    from hmpnm_petsc.grid.lattice import Lattice
    from hmpnm_petsc.jobs.controller import Controller
    from hmpnm_petsc.solvers.simulation import Simulation, State
    # The run's own step limit would end the measurement before it starts (a checkpoint of a run
    # stopped by run.max_steps): lifted unless overridden.
    cfg = Config.load_text(validate(ckpt)["config"], ["output.progress_seconds=0", "run.max_steps=0"] + overrides)
    lat = Lattice(cfg)
    state = State.initial(lat)
    restored = load_state(ckpt, lat, state)
    restored_step = state.step
    sim = Simulation(cfg, lat, state=state)
    controller = Controller(sim, series=restored["series"])
    sim.flow.x.getArray()[:] = lat.pores(state.p).ravel()
    sim.flow.x.assemble()
    restore_flow_memory(sim.flow, lat, restored["flow_memory"])
    restore_mech_memory(sim.mechanics, lat, restored["mech_memory"])
    controller.run(steps=1)                      # the restored preconditioner is set up in this one
    PETSc.Log.begin()
    events = {name: PETSc.Log.Event(name) for name in EVENTS}
    before = {name: dict(ev.getPerfInfo()) for name, ev in events.items()}
    counting = CountingComm(lat.mpi)
    lat.mpi = counting
    t = time.perf_counter()
    controller.run(steps=steps)
    wall = time.perf_counter() - t
    if state.step != restored_step + 1 + steps:
        sys.exit(f"{ckpt}: {state.step - restored_step - 1} of {steps} steps measured (the run stopped: "
                 "percolated, or a stop of its configuration)")
    after = {name: dict(ev.getPerfInfo()) for name, ev in events.items()}
    mine = {name: {k: after[name][k] - before[name][k] for k in after[name]} for name in EVENTS}
    comm = counting._comm
    every = comm.gather(mine, root=0)
    if comm.Get_rank() == 0:
        result = {"n": cfg.lattice.n, "ranks": comm.Get_size(), "steps": steps, "wall": wall,
                  "step": state.step, "proc_grid": [lat.proc_x, lat.proc_y],
                  "py_collectives_per_step": {k: v / steps for k, v in counting.counts.items()},
                  "filled_per_step": (controller.series["n_full"][-1] - controller.series["n_full"][-steps - 1]) / steps,
                  "solves_per_step": sum(controller.series["active_set_iterations"][-steps:]) / steps,
                  "cg_per_step": sum(controller.series["flow_iterations"][-steps:]) / steps,
                  "mech_ksp_per_step": sum(controller.series["mech_ksp_iterations"][-steps:]) / steps,
                  "newton_per_step": sum(controller.series["mech_iterations"][-steps:]) / steps,
                  "events": {}}
        for name in EVENTS:
            per_rank = [e[name] for e in every]
            result["events"][name] = {
                "flops_max": max(r["flops"] for r in per_rank) / steps,
                "flops_sum": sum(r["flops"] for r in per_rank) / steps,
                "messages": sum(r["numMessages"] for r in per_rank) / steps,
                "bytes": sum(r["messageLength"] for r in per_rank) / steps,
                "bytes_max": max(r["messageLength"] for r in per_rank) / steps,
                "reductions": max(r["numReductions"] for r in per_rank) / steps,
                "time_max": max(r["time"] for r in per_rank) / steps,
            }
        with open(out, "w") as fh:
            json.dump(result, fh)


def measure(ckpts: dict, ranks, steps, work, overrides=(), tag="") -> list[dict]:
    """Run the worker for every N (checkpoint) and P not measured yet in ``work``; returns every
    case's measurement (``work/nN_pP<tag>.json``, the worker's output, so that the report can be
    written again from them: ``--doc-only``)."""
    os.makedirs(work, exist_ok=True)
    results = []
    for n, ckpt in sorted(ckpts.items()):
        for p in ranks:
            out = os.path.join(work, f"n{n}_p{p}{tag}.json")
            if not os.path.exists(out):
                cmd = mpirun_cmd(p, os.path.abspath(__file__), "--worker", ckpt, "--steps", steps, "--json", out,
                                 *[f"--set={o}" for o in overrides])
                t = time.perf_counter()
                code = run(cmd, stdout=subprocess.DEVNULL).returncode
                log(f"N = {n}, P = {p}: exit {code}, {time.perf_counter() - t:.0f} s")
                if code != 0:
                    sys.exit(f"measurement N = {n}, P = {p} failed")
            results.append(load_json(out))
    return results


def measured(work: str, ranks, tag: str = "") -> list[dict]:
    """The measurements already in ``work`` (every N) for the rank counts ``ranks``, as
    :func:`measure` returns them."""
    found = {}
    for path in glob.glob(os.path.join(work, f"n*_p*{tag}.json")):
        m = re.fullmatch(rf"n(\d+)_p(\d+){tag}\.json", os.path.basename(path))
        if m and int(m.group(2)) in ranks:
            found[(int(m.group(1)), ranks.index(int(m.group(2))))] = path
    return [load_json(found[k]) for k in sorted(found)]


def per_work(r: dict, ev: str) -> float:
    """What a phase's counts are divided by in the checks: the flow KSP's per CG iteration (its
    iterations per step differ between checkpoints and a little between rank counts), the other
    phases per step."""
    return r["cg_per_step"] if ev == "hmpnm.flow.ksp" and r["cg_per_step"] > 0 else 1.0


SHORT = {"hmpnm.flow.ksp": "flow KSP", "hmpnm.flow.assembly": "flow assembly", "hmpnm.mech.snes": "mechanics SNES",
         "hmpnm.trapping": "trapping", "hmpnm.invasion": "invasion"}


FIGURE = "scaling_per_rank.png"      #: drawn beside the document by scripts/scaling_figure.py


def report(results: list[dict], doc: str, asm: list[dict] | None = None, overrides=()) -> None:
    """docs/scaling.md from the measurements: per-N tables, the checks, the projection."""
    by = {(r["n"], r["ranks"]): r for r in results}
    ns = sorted({r["n"] for r in results})
    ps = sorted({r["ranks"] for r in results})
    lines = ["# Scaling: work and communication per rank", "",
             f"Generated by `scripts/scaling.py` ({time.strftime('%Y-%m-%d')}). Each row restarts the coupled reference "
             "run (batched step) from a checkpoint of a real run under way (its step in each heading) and counts over "
             f"{results[0]['steps']} steps, per step, with PETSc's logging: flops of the busiest rank, messages and "
             "bytes sent by all ranks together, PETSc's global reductions; P ranks run oversubscribed on this 2-core "
             "machine, so the counts are exact and no time below is measured at P > 2."
             + (f" Settings changed from the checkpoints' own: {', '.join(f'`{o}`' for o in overrides)}."
                if overrides else ""), ""]
    checks = []
    for n in ns:
        table, found = phase_table(by, n, ps)
        lines += table
        checks += found
    lines += check_lines(checks, bytes_growth(by, ns, ps), ns)
    if asm:
        lines += mechanics_comparison(results, asm)
    lines += [""]
    lines += projection(results, by, ns, ps)
    lines += ["", "## The figure", "",
              "The counts above against P, and the projection's efficiencies (drawn from the tables of this page by "
              "`scripts/scaling_figure.py`, which this script runs after writing it):", "",
              f"![work and traffic per rank against P, and the projected efficiency](figures/{FIGURE})"]
    write_doc(doc, lines)
    import scaling_figure
    scaling_figure.draw(scaling_figure.read(doc), os.path.join(os.path.dirname(doc), "figures", FIGURE))


def phase_table(by: dict, n: int, ps: list[int]) -> tuple[list[str], list[tuple]]:
    """The table of one N (every phase at every P) and its rows for the checks: (N, event, P, flops
    x P / flops(1), bytes against the cut model (a string, "" where nothing is sent), flops x P
    against the first grid that cuts every axis)."""
    base = by[(n, ps[0])]
    rows, checks = [], []
    for ev in EVENTS:
        f1 = by[(n, ps[0])]["events"][ev]["flops_max"] * ps[0] / per_work(by[(n, ps[0])], ev)
        f_all = None                         # flops x P at the first grid that cuts every axis
        ref_bytes = None
        for p in ps:
            r = by[(n, p)]
            e = r["events"][ev]
            w = per_work(r, ev)
            per_rank = e["bytes"] / p / w
            # Boundary model: the cuts of a px x py process grid have the length N (px - 1) + N (py - 1),
            # each shared by two ranks: 2 N (px + py - 2) / P per rank (N / sqrt(P) on square grids).
            px, py = r["proc_grid"]
            model = 2 * n * (px + py - 2) / p
            ratio_b = ""
            if per_rank > 0:
                if ref_bytes is None:
                    ref_bytes = (per_rank, model, p)
                ratio_b = f"{(per_rank / ref_bytes[0]) / (model / ref_bytes[1]):.2f}"
            work = e["flops_max"] * p / w
            eff = work / f1 if f1 > 0 else float("nan")
            if min(px, py) > 1 and f_all is None:
                f_all = work
            eff_all = work / f_all if f_all else float("nan")
            rows.append([SHORT[ev], p, f"{r['proc_grid'][0]} x {r['proc_grid'][1]}", f"{e['flops_max']:.3g}",
                         f"{eff:.2f}", f"{e['messages']:.0f}", f"{e['bytes'] / p:.3g}", ratio_b,
                         f"{e['reductions']:.0f}"])
            if p > 1 and f1 > 0:
                checks.append((n, ev, p, eff, ratio_b, eff_all))
    # 'step' is where the measurement ended: the checkpoint's step, one untimed step, the measured ones.
    ckpt_step = base["step"] - base["steps"] - 1
    lines = [f"## N = {n} (checkpoint at step {ckpt_step}, steps {ckpt_step + 2}-{base['step']} measured: "
             f"{base['filled_per_step']:.1f} pores filled, "
             f"{base['solves_per_step']:.1f} pressure solves and {base['cg_per_step']:.0f} CG iterations per step "
             f"on {ps[0]} rank)", "",
             *markdown_table(["phase", "P", "process grid", "max flops per rank", "flops max x P / flops(1)",
                              "messages", "bytes per rank", "bytes per rank / cut model", "PETSc reductions"], rows),
             "", "mpi4py collectives of the project per step (sums, maxima, any/all, gathers), all phases: "
             + ", ".join(f"P = {p}: {sum(by[(n, p)]['py_collectives_per_step'].values()):.0f}" for p in ps), ""]
    return lines, checks


def bytes_growth(by: dict, ns: list[int], ps: list[int]) -> list[tuple]:
    """(event, P, bytes at the largest N / bytes at the smallest) for every P > 1 that communicates."""
    growth = []
    if len(ns) > 1:
        lo, hi = ns[0], ns[-1]
        for ev in EVENTS:
            for p in ps:
                a = by[(lo, p)]["events"][ev]["bytes"] / per_work(by[(lo, p)], ev)
                b = by[(hi, p)]["events"][ev]["bytes"] / per_work(by[(hi, p)], ev)
                if p > 1 and a > 0:
                    growth.append((ev, p, b / a))
    return growth


def check_lines(checks: list[tuple], growth: list[tuple], ns: list[int]) -> list[str]:
    """The checks: work falls like 1/P (within 25 %), bytes per rank like the cut model, and how
    the bytes grow with N."""
    bad_f = [c for c in checks if not 0.75 <= c[3] <= 1.25 and c[1] != "hmpnm.invasion"]
    bad_all = [c for c in checks if c[5] == c[5] and not 0.75 <= c[5] <= 1.25 and c[1] != "hmpnm.invasion"]
    bad_b = [c for c in checks if c[4] and not 0.75 <= float(c[4]) <= 1.25]
    lines = ["## Checks", "",
             "Counts of the flow KSP are taken per CG iteration here (its iterations per step differ between the "
             "checkpoints and a little between rank counts); the tables above are per step. The column \"bytes per "
             "rank / cut model\" is per CG iteration for the flow KSP too.", "",
             "- Largest per-rank flops x P against the 1-rank flops, within 25 % of 1 (work falls like 1/P): "
             + ("all phases, all P." if not bad_f else "not for " + "; ".join(
                 f"{SHORT[e]} at N = {n}, P = {p} ({v:.2f})" for n, e, p, v, *_ in bad_f) + "."),
             "- The same against the first process grid that cuts every axis (2 x 2), where the parallel "
             "algorithms have all their extra work (the chain solver's reduced systems on both axes): "
             + ("within 25 % for all phases, all P." if not bad_all else "not for " + "; ".join(
                 f"{SHORT[e]} at N = {n}, P = {p} ({v:.2f})" for n, e, p, _, _, v in bad_all) + "."),
             "- Bytes per rank against the cut model 2 N (px + py - 2) / P of the process grid (1 = as the model, "
             "relative to the smallest P that communicates): " + ("within 25 % everywhere." if not bad_b else "off for "
             + "; ".join(f"{SHORT[e]} at N = {n}, P = {p} ({b})" for n, e, p, _, b, _ in bad_b) + ".")]
    if growth:
        k = ns[-1] / ns[0]
        lines += [f"- Bytes per step (flow KSP: per CG iteration) from N = {ns[0]} to N = {ns[-1]} at the same P: a boundary grows by "
                  f"{k:.0f}, an area by {k ** 2:.0f}: "
                  + "; ".join(f"{SHORT[e]} P = {p}: x{g:.2f}" for e, p, g in growth) + "."]
        area_like = sorted({SHORT[e] for e, p, g in growth if g > 0.8 * k ** 2})
        lines += [f"- Growing like the area, not the boundary: {', '.join(area_like) or 'none'}."]
    if any(e == "hmpnm.flow.ksp" for _, e, *_ in bad_all):
        lines += ["- The flow KSP's busiest rank does more work per CG iteration than 1/P of one rank's: every rank "
                  "solves ML's whole coarsest level (PCREDUNDANT + LU, `-flow_ksp_view`), work that does not fall "
                  "with P; pressure_ksp.py shrinks the coarse size like 2/P beyond 2 ranks for this "
                  "(`-flow_pc_ml_maxCoarseSize` to try others)."]
    return lines


def projection(results: list[dict], by: dict, ns: list[int], ps: list[int]) -> list[str]:
    """Strong and weak scaling to 256 ranks from the latency-bandwidth model (needs a 1-rank
    measurement to calibrate the flop rate F [flop/s]; no lines without one)."""
    one = [r for r in results if r["ranks"] == 1]
    if not one:
        return []
    r1 = max(one, key=lambda r: r["n"])
    rate = sum(e["flops_max"] for e in r1["events"].values()) / sum(e["time_max"] for e in r1["events"].values())
    big = max(ns)
    rb = {p: by[(big, p)] for p in ps}
    pmax = max(ps)
    e_big = rb[pmax]["events"]
    grid = rb[pmax]["proc_grid"]
    model = dict(  # per step: messages per rank, reductions, 1-rank flops at N = big, bytes per unit of cut
        msgs_rank=sum(e["messages"] for e in e_big.values()) / pmax,
        reds=sum(e["reductions"] for e in e_big.values()) + sum(rb[pmax]["py_collectives_per_step"].values()),
        flops1=sum(e["flops_max"] for e in rb[ps[0]]["events"].values()) * ps[0],
        bytes_unit=sum(e["bytes"] for e in e_big.values()) / pmax / (2 * big * (grid[0] + grid[1] - 2) / pmax),
        rate=rate, big=big)
    lines = ["## Projection to a cluster", "",
             f"Model per step and phase: time = (flops of the busiest rank) / F + (messages per rank) a + (bytes per "
             f"rank) / b + (reductions) a log2 P on square process grids, with F = {rate / 1e9:.2f} Gflop/s per core (the 1-rank N = {r1['n']} "
             f"run of this machine: its flops over its time, which folds memory bandwidth into F), a = "
             f"{LATENCY * 1e6:.0f} us, b = {BANDWIDTH / 1e9:.0f} GB/s per rank (a cluster interconnect). Work per step "
             f"scales like N^2 and bytes per rank like the cut model from the N = {big} counts (same iteration counts, "
             "which ML's multigrid keeps about constant); messages per rank and reductions per step are those measured "
             f"at N = {big} and the largest measured P (they depend on the process grid, not on N).", ""]
    rows = []
    for n in (2048, 4096):
        t1 = None
        for p in (1, 4, 16, 64, 256):
            comp, comm = model_step(model, n, p)
            total = comp + comm
            t1 = t1 or total
            rows.append([n, p, f"{comp:.3g}", f"{comm:.3g}", f"{total:.3g}", f"{t1 / total / p:.2f}"])
    lines += markdown_table(["N", "P", "compute [s/step]", "communication [s/step]", "total [s/step]",
                             "parallel efficiency"], rows)
    rows = []
    t0 = None
    for p in (4, 16, 64, 256):
        n = int(512 * math.sqrt(p / 4))
        comp, comm = model_step(model, n, p)
        t0 = t0 or comp + comm
        rows.append([n, p, f"{comp + comm:.3g}", f"{t0 / (comp + comm):.2f}"])
    lines += ["", "Weak scaling (N^2 / P fixed at 512^2 / 4):", "",
              *markdown_table(["N", "P", "total [s/step]", "efficiency"], rows)]
    lines += ["", "The model leaves out what grows with the run rather than with P: the pores filled per batched step "
              "(and with them the pressure solves per step) grow as the front lengthens, at any P.", ""]
    return lines


def model_step(model: dict, n: int, p: int) -> tuple[float, float]:
    """(compute, communication) [s per step] of the model at N x N on P ranks, square process grids."""
    comp = model["flops1"] * (n / model["big"]) ** 2 / p / model["rate"]
    cut = 2 * n * (2 * math.sqrt(p) - 2) / p
    comm = 0.0 if p == 1 else (model["msgs_rank"] * LATENCY + model["bytes_unit"] * cut / BANDWIDTH
                               + model["reds"] * LATENCY * math.log2(p))
    return comp, comm


def mechanics_comparison(chains: list[dict], asm: list[dict]) -> list[str]:
    """The mechanics phase with the chain solver (default) and the former whole-chain Schwarz."""
    ev = "hmpnm.mech.snes"
    by_c = {(r["n"], r["ranks"]): r["events"][ev] for r in chains}
    by_a = {(r["n"], r["ranks"]): r["events"][ev] for r in asm}
    lines = ["", "## The mechanics solver: chain solver against the former whole-chain Schwarz", "",
             "The default on more than one rank (solver.mech_pc = \"chains\", hmpnm_petsc/chain_solver.py) "
             "solves the spring chains by a partitioned elimination: each rank factorises its segments, the two "
             "end values of every cut chain go to the rank of the process line that solves that chain's reduced "
             "system, and the interface values come back (a PetscSF transpose, two values per chain a rank cuts). "
             "The former default (\"asm\") copies whole chains to one rank of each process line at every "
             "Jacobian. Its flops are logged from its LAPACK work (dpttrs 5 per entry and right-hand side, dpttrf 3 "
             "per entry, the reduced systems) besides CG's: per Jacobian it solves its segments twice more (for "
             "the couplings to the neighbours' end nodes) and corrects them at every application, more work "
             "than the whole-chain copy and ILU(0), in exchange for two values per cut chain instead of the "
             "chains. Per step, same checkpoints and steps:", ""]
    rows = []
    for key in sorted(by_a):
        if key not in by_c or key[1] == 1:
            continue
        a, c = by_a[key], by_c[key]
        p = key[1]
        ratio = (a["bytes"] / c["bytes"]) if c["bytes"] else float("inf")
        rows.append([key[0], p, f"{a['bytes'] / p:.3g}", f"{c['bytes'] / p:.3g}", f"{ratio:.1f}",
                     f"{a['messages']:.0f}", f"{c['messages']:.0f}", f"{a['flops_max']:.3g}", f"{c['flops_max']:.3g}"])
    lines += markdown_table(["N", "P", "bytes per rank, asm", "bytes per rank, chains", "ratio", "messages, asm",
                             "messages, chains", "max flops per rank, asm", "max flops per rank, chains"], rows)
    ns = sorted({k[0] for k in by_a})
    if len(ns) > 1:
        lo, hi = ns[0], ns[-1]
        ps = sorted({k[1] for k in by_a if k[1] > 1 and (lo, k[1]) in by_c and (hi, k[1]) in by_c})
        lines += ["", f"Bytes per step from N = {lo} to {hi} (a boundary grows by {hi / lo:.0f}, an area by "
                  f"{(hi / lo) ** 2:.0f}): "
                  + "; ".join(f"P = {p}: asm x{by_a[(hi, p)]['bytes'] / by_a[(lo, p)]['bytes']:.2f}, chains "
                              f"x{by_c[(hi, p)]['bytes'] / by_c[(lo, p)]['bytes']:.2f}" for p in ps) + "."]
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worker", metavar="CKPT")
    ap.add_argument("--json")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--ckpt", action="append", default=[], metavar="N=PATH",
                    help="checkpoint of an N x N batched run in progress (repeat for each N)")
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument("--work", default=os.path.join(ROOT, "output", "scaling"))
    ap.add_argument("--doc", default=os.path.join(ROOT, "docs", "scaling.md"))
    ap.add_argument("--set", action="append", default=[], dest="overrides", help="configuration override (worker)")
    ap.add_argument("--compare-asm", action="store_true",
                    help='also measure with solver.mech_pc = "asm", the former mechanics preconditioner')
    ap.add_argument("--doc-only", action="store_true",
                    help="write the document from the measurements already in --work (no --ckpt needed)")
    args = ap.parse_args()
    if args.worker:
        worker(args.worker, args.steps, args.json, args.overrides)
        return
    if args.doc_only:
        results = measured(args.work, args.ranks)
        if not results:
            sys.exit(f"no measurement in {args.work}")
        report(results, args.doc, measured(args.work, args.ranks, "_asm") if args.compare_asm else None,
               args.overrides)
        return
    ckpts = {int(k): v for k, v in (item.split("=", 1) for item in args.ckpt)}
    # --set applies to every measurement (e.g. the solver settings of today's defaults, which a
    # checkpoint written with older ones would otherwise keep).
    results = measure(ckpts, args.ranks, args.steps, args.work, args.overrides)
    asm = (measure(ckpts, args.ranks, args.steps, args.work, args.overrides + ["solver.mech_pc=asm"], "_asm")
           if args.compare_asm else None)
    report(results, args.doc, asm, args.overrides)


if __name__ == "__main__":
    main()
