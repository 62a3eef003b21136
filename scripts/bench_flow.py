"""Benchmark of the step loop: time per event step, split into flow and mechanics phases, on 1 and 2 ranks.

For every lattice size N (``--sizes``) and rank count K (``--ranks``) the driver runs itself in
worker mode under ``mpirun -n K``.  The worker builds the reference case (defaults of
``hmpnm_petsc.core.config``, only ``lattice.n`` changed, no output; mechanics on unless ``--rigid``
sets ``mechanics.enabled=false``), runs ``--warmup`` untimed steps (the first step sets up GAMG)
and then ``--steps`` timed steps, and prints one JSON line on rank 0.  The driver collects these
lines and prints two tables, one row per (N, K).

Table 1, the step (printed row by row as the cases finish):

  assembly   PETSc log event ``hmpnm.flow.assembly`` (throat classification + matrix/rhs fill)
  ksp        ``hmpnm.flow.ksp`` (the CG/GAMG solves of all active-set iterations)
  invasion   ``hmpnm.invasion`` (event time step, saturation update)
  trapping   ``hmpnm.trapping`` (connected components + ghost exchange of reach flags)
  mech       wall time of ``Simulation._deform`` (mechanics SNES solve + aperture update), timed
             by the worker around the method; 0 with ``--rigid``
  other      total minus the five columns before it (ghost scatters, reductions, percolation
             check, series bookkeeping)
  total      wall time of the timed steps (between barriers) per step; steps/s = 1 / total
  AS it      mean active-set iterations per step; KSP it: mean flow KSP iterations per step
  speedup    total time per step on the smallest rank count of ``--ranks`` divided by this row's,
             both measured in this run

Table 2, the mechanics (printed after table 1; all zero with ``--rigid``):

  residual   ``hmpnm.mech.residual`` (SNES function evaluations, line search included)
  jacobian   ``hmpnm.mech.jacobian`` (tangent stiffness fill + assembly)
  pcsetup    PETSc's ``PCSetUp`` inside ``_deform`` (GAMG setup of the mechanics KSP, once per
             Jacobian; PETSc logs it outside ``KSPSolve``)
  kspsolve   PETSc's ``KSPSolve`` inside ``_deform`` (CG iterations of the mechanics KSP)
  snes       ``hmpnm.mech.snes`` (the whole SNES solve; contains the four disjoint columns before
             it, the rest is line search and convergence tests)
  update     mech (table 1) minus snes: aperture update, open-contact count, ghost scatters
  res/st     residual evaluations per step; jac/st: Jacobian evaluations per step
  Newton     mean Newton iterations per step (series ``mech_iterations``)
  KSP it     mean mechanics KSP iterations per step (series ``mech_ksp_iterations``);
             KSP/Newt = KSP it / Newton
  mech/flow  mech (table 1) / (assembly + ksp), per step

``pcsetup`` and ``kspsolve`` are separated from the flow solver's by a PETSc log stage
(``bench.mechanics``) that the worker pushes around ``_deform``: they are read in that stage only,
the ``hmpnm.*`` events are summed over the main stage and that stage.

Phase times are ms per step, the difference of the cumulative times after/before the timed steps,
maximum over ranks (so on several ranks 'other' and 'update' can come out slightly negative).
Timed steps must end before breakthrough (N=50 percolates after ~1300 steps); a worker that
percolates is flagged with '*'.

Run (from the repository root; ~4 minutes on a 2-core machine with the defaults, about a third of
that with ``--rigid``)::

    /usr/bin/python3 scripts/bench_flow.py [--sizes 50 100 200 400] [--ranks 1 2] [--steps 20] [--rigid]
                                           [--set mechanics.shear_ratio=1 ...]

Arguments after ``--`` are passed to PETSc in the workers, e.g. ``-- -flow_pc_type hypre`` or
``-- -mech_snes_ksp_ew``.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time

from _common import PYTHON, mpirun_cmd, run, set_args

PHASES = {"assembly": "hmpnm.flow.assembly", "ksp": "hmpnm.flow.ksp",
          "invasion": "hmpnm.invasion", "trapping": "hmpnm.trapping"}
MECH = {"residual": "hmpnm.mech.residual", "jacobian": "hmpnm.mech.jacobian",
        "pcsetup": "PCSetUp", "kspsolve": "KSPSolve", "snes": "hmpnm.mech.snes"}
COUNTS = ("residual", "jacobian")          # events whose call counts are reported per step
STAGE = "bench.mechanics"
STAGE_ONLY = ("pcsetup", "kspsolve")       # PETSc's own events: also used by the flow solver
TAG = "BENCH_JSON "


def worker(n: int, steps: int, warmup: int, rigid: bool, petsc_args: list[str], extra=()) -> None:
    """Run one case on the ranks of COMM_WORLD; rank 0 prints ``TAG + json``.  ``extra``: more
    ``section.key=value`` overrides of the configuration."""
    import petsc4py
    petsc4py.init(sys.argv[:1] + petsc_args)
    from petsc4py import PETSc
    PETSc.Log.begin()
    from mpi4py import MPI
    import numpy as np
    from hmpnm_petsc.core.config import Config
    from hmpnm_petsc.grid.lattice import Lattice
    from hmpnm_petsc.jobs.controller import Controller
    from hmpnm_petsc.solvers.simulation import Simulation

    comm = MPI.COMM_WORLD
    stage = PETSc.Log.Stage(STAGE)
    t_setup = time.perf_counter()
    overrides = [f"lattice.n={n}", "output.progress_seconds=0"]
    if rigid:
        overrides.append("mechanics.enabled=false")
    cfg = Config.load(None, overrides + list(extra))
    sim = Simulation(cfg, Lattice(cfg))
    controller = Controller(sim)

    deform_time = time_deform(sim, stage)
    controller.run(steps=warmup)
    t_setup = time.perf_counter() - t_setup

    names = {**PHASES, **MECH}
    events = {k: PETSc.Log.Event(name) for k, name in names.items()}

    def sample():
        """Cumulative [times of all events..., deform time, counts of COUNTS...] on this rank."""
        info = {k: [ev.getPerfInfo(s) for s in ((stage.id,) if k in STAGE_ONLY else (0, stage.id))]
                for k, ev in events.items()}
        return np.array([sum(i["time"] for i in info[k]) for k in names] + [deform_time[0]]
                        + [sum(i["count"] for i in info[k]) for k in COUNTS], dtype=float)

    before = sample()
    comm.Barrier()
    t0 = time.perf_counter()
    controller.run(steps=steps)
    comm.Barrier()
    wall = time.perf_counter() - t0
    delta = sample() - before
    phase = np.empty_like(delta)
    comm.Allreduce(delta, phase, op=MPI.MAX)
    wall = comm.allreduce(wall, op=MPI.MAX)

    if comm.rank == 0:
        row = result_row(sim, controller.series, names, phase, steps)
        row.update(n=n, ranks=comm.size, steps=steps, total=wall / steps, setup_s=t_setup, rigid=rigid)
        print(TAG + json.dumps(row), flush=True)
    return sim


def time_deform(sim, stage) -> list[float]:
    """Time the mechanics part of the step (``Simulation._deform``: SNES + aperture update) and log
    it in its own PETSc stage; returns the one-element list that accumulates its wall time [s]."""
    deform_time = [0.0]
    deform = sim._deform

    def timed_deform(k):
        stage.push()
        t = time.perf_counter()
        try:
            deform(k)
        finally:
            deform_time[0] += time.perf_counter() - t
            stage.pop()
    sim._deform = timed_deform
    return deform_time


def result_row(sim, ser: dict, names: dict, phase, steps: int) -> dict:
    """The JSON row of the timed steps: event times [s per step] (maximum over ranks), event
    counts per step, and the iteration counts per step from the series."""
    import numpy as np
    row = {k: float(v) / steps for k, v in zip(names, phase)}
    row["mech"] = float(phase[len(names)]) / steps
    row.update({f"n_{k}": float(v) / steps for k, v in zip(COUNTS, phase[len(names) + 1:])})
    row.update(as_it=float(np.mean(ser["active_set_iterations"][-steps:])),
               ksp_it=float(np.mean(ser["flow_iterations"][-steps:])),
               newton_it=float(np.mean(ser["mech_iterations"][-steps:])),
               mech_ksp_it=float(np.mean(ser["mech_ksp_iterations"][-steps:])),
               filled=float(np.mean(np.diff(ser["n_full"][-steps - 1:]))), pc=sim.flow.pc_type,
               pc_setups=sim.flow.pc_setups,
               percolated=bool(sim.state.percolated))
    return row


def run_case(n: int, k: int, args, petsc_args: list[str]) -> dict | None:
    """Launch one worker under mpirun and return its JSON row (None on failure)."""
    cmd = mpirun_cmd(k, os.path.abspath(__file__), "--worker", n, args.steps, "--warmup", args.warmup,
                     *(["--rigid"] if args.rigid else []), *set_args(args.set),
                     "--", *petsc_args)
    proc = run(cmd, capture_output=True, text=True)
    rows = [json.loads(line[len(TAG):]) for line in proc.stdout.splitlines() if line.startswith(TAG)]
    if proc.returncode != 0 or not rows:
        print(f"N={n} ranks={k} failed (exit {proc.returncode}): {shlex.join(cmd)}\n"
              f"{(proc.stdout + proc.stderr)[-2000:]}", file=sys.stderr)
        return None
    return rows[0]


def flow_row(r: dict, base: float | None) -> str:
    ms = {key: 1e3 * r[key] for key in (*PHASES, "mech", "total")}
    other = ms["total"] - sum(ms[key] for key in (*PHASES, "mech"))
    speedup = f"{base / r['total']:7.2f}" if base else f"{'-':>7}"
    flag = "*" if r["percolated"] else " "
    return (f"{r['n']:>5} {r['ranks']:>5} {r['steps']:>5}{flag}| "
            + " ".join(f"{ms[key]:8.2f}" for key in (*PHASES, "mech"))
            + f" {other:8.2f} {ms['total']:8.2f} | {1 / r['total']:8.2f} {r['as_it']:6.2f} "
            f"{r['ksp_it']:6.1f} {speedup}")


def mech_row(r: dict) -> str:
    ms = {key: 1e3 * r[key] for key in (*MECH, "mech")}
    update = ms["mech"] - ms["snes"]
    flow = r["assembly"] + r["ksp"]
    ratio = r["mech"] / flow if flow > 0 else 0.0
    per_newton = r["mech_ksp_it"] / r["newton_it"] if r["newton_it"] > 0 else 0.0
    return (f"{r['n']:>5} {r['ranks']:>5} | " + " ".join(f"{ms[key]:8.2f}" for key in MECH)
            + f" {update:8.2f} | {r['n_residual']:6.2f} {r['n_jacobian']:6.2f} {r['newton_it']:6.2f} "
            f"{r['mech_ksp_it']:6.1f} {per_newton:8.1f} | {ratio:9.2f}")


def main() -> None:
    argv = sys.argv[1:]
    petsc_args = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[50, 100, 200, 400], help="lattice sizes N")
    p.add_argument("--ranks", type=int, nargs="+", default=[1, 2], help="MPI rank counts")
    p.add_argument("--steps", type=int, default=20, help="timed steps per case")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps before timing (>= 1)")
    p.add_argument("--rigid", action="store_true", help="run with mechanics.enabled=false")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a configuration override for every case, as `hmpnm run --set` takes it "
                        "(e.g. mechanics.shear_ratio=1); repeatable")
    p.add_argument("--worker", type=int, nargs=2, metavar=("N", "STEPS"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        worker(*args.worker, args.warmup, args.rigid, petsc_args, args.set)
        return

    head = (f"{'N':>5} {'ranks':>5} {'steps':>5} | {'assembly':>8} {'ksp':>8} {'invasion':>8} "
            f"{'trapping':>8} {'mech':>8} {'other':>8} {'total':>8} | {'steps/s':>8} {'AS it':>6} "
            f"{'KSP it':>6} {'speedup':>7}")
    print(f"phase times in ms per step (max over ranks), {args.warmup} warm-up steps excluded; "
          f"mechanics {'off (--rigid)' if args.rigid else 'on'}; python {PYTHON}"
          + (f"; PETSc options {' '.join(petsc_args)}" if petsc_args else "")
          + (f"; overrides {' '.join(args.set)}" if args.set else ""))
    print(head + "\n" + "-" * len(head), flush=True)
    base_k = min(args.ranks)
    rows = []
    for n in args.sizes:
        base = None
        for k in sorted(args.ranks):
            r = run_case(n, k, args, petsc_args)
            if r is None:
                print(f"{n:>5} {k:>5}   failed", flush=True)
                continue
            base = r["total"] if k == base_k else base
            rows.append(r)
            print(flow_row(r, base), flush=True)

    head = (f"{'N':>5} {'ranks':>5} | " + " ".join(f"{key:>8}" for key in MECH) + f" {'update':>8} | "
            f"{'res/st':>6} {'jac/st':>6} {'Newton':>6} {'KSP it':>6} {'KSP/Newt':>8} | {'mech/flow':>9}")
    print("\nmechanics per step: times in ms (max over ranks); pcsetup, kspsolve, residual and jacobian "
          "are inside snes; mech/flow = mech / (assembly + ksp)")
    print(head + "\n" + "-" * len(head))
    for r in rows:
        print(mech_row(r), flush=True)


if __name__ == "__main__":
    main()
