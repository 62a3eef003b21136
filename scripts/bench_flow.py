"""Benchmark of the rigid-lattice step loop: time per event step, split by phase, on 1 and 2 ranks.

For every lattice size N (``--sizes``) and rank count K (``--ranks``) the driver runs itself in
worker mode under ``mpirun -n K``.  The worker builds the reference case (defaults of
``hmpnm_petsc.config``, only ``lattice.n`` changed, no output), runs ``--warmup`` untimed steps (the
first step sets up GAMG) and then ``--steps`` timed steps, and prints one JSON line on rank 0.  The
driver collects these lines and prints one table row per (N, K):

  assembly   PETSc log event ``hmpnm.flow.assembly`` (throat classification + matrix/rhs fill)
  ksp        ``hmpnm.flow.ksp`` (the CG/GAMG solves of all active-set iterations)
  invasion   ``hmpnm.invasion`` (event time step, saturation update)
  trapping   ``hmpnm.trapping`` (connected components + ghost exchange of reach flags)
  other      total minus the four phases (ghost scatters, reductions, series bookkeeping)
  total      wall time of the timed steps (between barriers) per step; steps/s = 1 / total
  AS it      mean active-set iterations per step; KSP it: mean KSP iterations per step
  speedup    total time per step on the smallest rank count of ``--ranks`` divided by this row's,
             both measured in this run

Phase times are ms per step, the difference of PETSc's cumulative event times after/before the
timed steps, maximum over ranks.  Timed steps must end before breakthrough (N=50 percolates after
~1300 steps); a worker that percolates is flagged with '*'.

Run (from the repository root; ~2 minutes on a 2-core machine with the defaults)::

    /usr/bin/python3 scripts/bench_flow.py [--sizes 50 100 200 400] [--ranks 1 2] [--steps 30]

Arguments after ``--`` are passed to PETSc in the workers, e.g. ``-- -flow_pc_type hypre``.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PHASES = {"assembly": "hmpnm.flow.assembly", "ksp": "hmpnm.flow.ksp",
          "invasion": "hmpnm.invasion", "trapping": "hmpnm.trapping"}
TAG = "BENCH_JSON "
MPIRUN = ["mpirun", "--allow-run-as-root", "--oversubscribe"]


def worker(n: int, steps: int, warmup: int, petsc_args: list[str]) -> None:
    """Run one case on the ranks of COMM_WORLD; rank 0 prints ``TAG + json``."""
    import petsc4py
    petsc4py.init(sys.argv[:1] + petsc_args)
    from petsc4py import PETSc
    PETSc.Log.begin()
    from mpi4py import MPI
    import numpy as np
    sys.path.insert(0, ROOT)
    from hmpnm_petsc.config import Config
    from hmpnm_petsc.lattice import Lattice
    from hmpnm_petsc.simulation import Simulation

    comm = MPI.COMM_WORLD
    t_setup = time.perf_counter()
    cfg = Config.load(None, [f"lattice.n={n}", "output.progress_seconds=0"])
    sim = Simulation(cfg, Lattice(cfg))
    for _ in range(warmup):
        sim.step()
    t_setup = time.perf_counter() - t_setup

    events = {k: PETSc.Log.Event(name) for k, name in PHASES.items()}
    before = np.array([events[k].getPerfInfo()["time"] for k in PHASES])
    comm.Barrier()
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step()
    comm.Barrier()
    wall = time.perf_counter() - t0
    after = np.array([events[k].getPerfInfo()["time"] for k in PHASES])
    phase = np.empty_like(after)
    comm.Allreduce(after - before, phase, op=MPI.MAX)
    wall = comm.allreduce(wall, op=MPI.MAX)

    if comm.rank == 0:
        ser = sim.series
        row = {k: float(v) / steps for k, v in zip(PHASES, phase)}
        row.update(n=n, ranks=comm.size, steps=steps, total=wall / steps, setup_s=t_setup,
                   as_it=float(np.mean(ser["active_set_iterations"][-steps:])),
                   ksp_it=float(np.mean(ser["flow_iterations"][-steps:])),
                   percolated=bool(sim.state.percolated))
        print(TAG + json.dumps(row), flush=True)


def run_case(n: int, k: int, args, petsc_args: list[str]) -> dict | None:
    """Launch one worker under mpirun and return its JSON row (None on failure)."""
    cmd = MPIRUN + ["-n", str(k), sys.executable, os.path.abspath(__file__), "--worker", str(n),
                    str(args.steps), "--warmup", str(args.warmup), "--"] + petsc_args
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    rows = [json.loads(line[len(TAG):]) for line in proc.stdout.splitlines() if line.startswith(TAG)]
    if proc.returncode != 0 or not rows:
        print(f"N={n} ranks={k} failed (exit {proc.returncode}): {shlex.join(cmd)}\n"
              f"{(proc.stdout + proc.stderr)[-2000:]}", file=sys.stderr)
        return None
    return rows[0]


def main() -> None:
    argv = sys.argv[1:]
    petsc_args = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[50, 100, 200, 400], help="lattice sizes N")
    p.add_argument("--ranks", type=int, nargs="+", default=[1, 2], help="MPI rank counts")
    p.add_argument("--steps", type=int, default=30, help="timed steps per case")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps before timing (>= 1)")
    p.add_argument("--worker", type=int, nargs=2, metavar=("N", "STEPS"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        worker(*args.worker, args.warmup, petsc_args)
        return

    head = (f"{'N':>5} {'ranks':>5} {'steps':>5} | {'assembly':>8} {'ksp':>8} {'invasion':>8} "
            f"{'trapping':>8} {'other':>8} {'total':>8} | {'steps/s':>8} {'AS it':>6} {'KSP it':>6} "
            f"{'speedup':>7}")
    print(f"phase times in ms per step (max over ranks), {args.warmup} warm-up steps excluded; "
          f"python {sys.executable}" + (f"; PETSc options {' '.join(petsc_args)}" if petsc_args else ""))
    print(head + "\n" + "-" * len(head), flush=True)
    base_k = min(args.ranks)
    for n in args.sizes:
        base = None
        for k in sorted(args.ranks):
            r = run_case(n, k, args, petsc_args)
            if r is None:
                print(f"{n:>5} {k:>5}   failed", flush=True)
                continue
            base = r["total"] if k == base_k else base
            ms = {key: 1e3 * r[key] for key in (*PHASES, "total")}
            other = ms["total"] - sum(ms[key] for key in PHASES)
            speedup = f"{base / r['total']:7.2f}" if base else f"{'-':>7}"
            flag = "*" if r["percolated"] else " "
            print(f"{n:>5} {k:>5} {r['steps']:>5}{flag}| " + " ".join(f"{ms[key]:8.2f}" for key in PHASES)
                  + f" {other:8.2f} {ms['total']:8.2f} | {1 / r['total']:8.1f} {r['as_it']:6.2f} "
                  f"{r['ksp_it']:6.1f} {speedup}", flush=True)


if __name__ == "__main__":
    main()
