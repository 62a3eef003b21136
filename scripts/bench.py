"""Performance report: per-step cost split, solver comparison, memory and scaling to percolation.

Writes ``docs/performance.md`` (and ``figures/scaling.png`` beside it) and prints it.  Plain
Python (time.perf_counter and PETSc log events); nothing is asserted on timings.  The measurements
go to ``--json`` (default ``output/bench/performance.json``), saved after every part, and the
document is written from that file alone (again after every part, so that an interrupted run
leaves its finished parts); ``--from-json FILE`` writes it again from saved measurements.

Parts (each measured in this run):

1. Per-step split for N in ``--sizes`` on 1 and 2 ranks: ``scripts/bench_flow.py``'s worker (PETSc
   events ``hmpnm.flow.assembly``, ``hmpnm.flow.ksp``, ``hmpnm.invasion``, ``hmpnm.trapping`` and
   the timed ``Simulation._deform``) is imported and run under ``mpirun`` by this script's own
   worker, which adds the output cost (one snapshot of ``hmpnm_petsc.io.writer.Writer``, measured after
   the timed steps and divided by ``output.every``) and the peak resident memory (``ru_maxrss``
   summed over ranks).  The active-set iterations are inside assembly + ksp (their count is shown).
2. Pressure solve of one step (1 rank): the last assembled matrix/rhs of ``PressureSolver`` after a
   few steps, solved by PETSc CG+GAMG (options of ``PressureKSP._make``, setup included, and a re-solve
   with the setup reused), by ``scipy.sparse.linalg.spsolve`` and by pyamg (smoothed aggregation +
   CG, setup included; skipped if pyamg cannot be imported -- add it with e.g.
   ``pip install --no-deps --target /tmp/pyamg_site pyamg==5.0.1`` and ``--pyamg-path``).
3. Full runs of the reference case (runs/reference.toml) to percolation for small N on 2 ranks via
   the CLI; steps and wall time are fitted against N on log-log axes and extrapolated to N = 1024.

Run from the repository root::

    /usr/bin/python3 scripts/bench.py            # full report (~15-20 min on 2 cores)
    /usr/bin/python3 scripts/bench.py --quick    # smaller sizes (~3 min)
    /usr/bin/python3 scripts/bench.py --from-json output/bench/performance.json   # the document again
    /usr/bin/python3 scripts/bench.py --from-json output/bench/performance.json --reread-large \
        --large-run output/large/n512      # again, with the large run read anew (it percolated since)
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os
import platform
import re
import shlex
import shutil
import sys
import tempfile
import time

from _common import (BATCHED_SOLVER, MPIRUN, PYTHON, ROOT, cli_cmd, load_json, log, markdown_table, mpirun_cmd, python_cmd, read_run,
                     pyplot, run, save_json, set_args, write_doc)
import bench_flow  # (reused: worker, PHASES, TAG; scripts/ is on sys.path)

TAG2 = "BENCH2_JSON "
OUTPUT_EVERY = 100          # output.every of runs/reference.toml: one snapshot per 100 steps


# ----------------------------------------------------------------------------------------- workers
def step_worker(n: int, steps: int, warmup: int, rule: str = "event", dim: int = 2) -> None:
    """bench_flow.worker plus output cost and peak memory (run under mpirun)."""
    import petsc4py
    petsc4py.init(sys.argv[:1])
    import resource
    from mpi4py import MPI
    solver = list(BATCHED_SOLVER) if rule == "batched" else []
    sim = bench_flow.worker(n, steps, warmup, False, [], extra=[f"run.step_rule={rule}", f"lattice.dim={dim}", *solver])
    comm = MPI.COMM_WORLD
    rss_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss = comm.allreduce(rss_kib * 1024, op=MPI.SUM)
    rss_max = comm.allreduce(rss_kib * 1024, op=MPI.MAX)

    from hmpnm_petsc.io.writer import Writer
    tmp = tempfile.mkdtemp(prefix="hmpnm_bench_") if comm.rank == 0 else None
    tmp = comm.bcast(tmp, root=0)
    writer = Writer(tmp, sim.cfg, sim.lat)
    writer.initial(sim)
    times = []
    for i in range(2):
        comm.Barrier()
        t = time.perf_counter()
        writer.snapshot(f"step_{i}", sim)
        comm.Barrier()
        times.append(time.perf_counter() - t)
    every = OUTPUT_EVERY
    if comm.rank == 0:
        shutil.rmtree(tmp, ignore_errors=True)
        print(TAG2 + json.dumps(dict(n=n, ranks=comm.size, rss=rss, rss_max_rank=rss_max,
                                     snapshot=min(times), output=min(times) / every, every=every)),
              flush=True)


def solver_worker(n: int, steps: int, pyamg_path: str | None) -> None:
    """One rank: pressure system of the last step, PETSc vs spsolve vs pyamg."""
    import numpy as np
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla
    from hmpnm_petsc.core.config import Config
    from hmpnm_petsc.grid.lattice import Lattice
    from hmpnm_petsc.solvers.simulation import Simulation

    cfg = Config.load(None, [f"lattice.n={n}", "output.progress_seconds=0"])
    sim = Simulation(cfg, Lattice(cfg))
    for _ in range(steps):
        sim.step()
    fl = sim.flow
    A, b = fl.mat, fl.b
    ai, aj, av = A.getValuesCSR()
    Acsr = sp.csr_matrix((av, aj, ai), shape=A.getSize())
    bn = b.getArray().copy()
    out = dict(n=n, unknowns=int(Acsr.shape[0]), nnz=int(Acsr.nnz), steps=steps,
               rtol=cfg.solver.flow_rtol, pc=fl.pc_type)

    def petsc_solve(reset: bool):
        if reset:
            fl.reset_preconditioner()
        x = A.createVecRight()
        x.set(0.0)
        t = time.perf_counter()
        fl.ksp.solve(b, x)
        dt = time.perf_counter() - t
        return dt, x.getArray().copy(), fl.ksp.getIterationNumber()

    t1, x1, it1 = petsc_solve(True)       # setup + solve
    t2, x2, it2 = petsc_solve(False)      # re-solve, multigrid hierarchy reused
    out.update(petsc_setup_solve=t1, petsc_resolve=t2, petsc_its=it2)

    t = time.perf_counter()
    xs = spla.spsolve(Acsr.tocsc(), bn)
    out["spsolve"] = time.perf_counter() - t
    ref = np.linalg.norm(xs)
    out["petsc_reldiff"] = float(np.linalg.norm(x1 - xs) / ref)

    try:
        if pyamg_path:
            sys.path.insert(0, pyamg_path)
        import pyamg
        t = time.perf_counter()
        ml = pyamg.smoothed_aggregation_solver(Acsr)
        res = []
        xa = ml.solve(bn, tol=cfg.solver.flow_rtol, accel="cg", maxiter=1000, residuals=res)
        out["pyamg"] = time.perf_counter() - t
        out["pyamg_its"] = len(res) - 1
        out["pyamg_reldiff"] = float(np.linalg.norm(xa - xs) / ref)
        out["pyamg_version"] = pyamg.__version__
    except ImportError as exc:
        out["pyamg_error"] = str(exc)
    print(TAG2 + json.dumps(out), flush=True)


# ------------------------------------------------------------------------------------------ measuring
def run_tagged(cmd: list[str]) -> list[dict]:
    """Run a worker and return the JSON rows it printed (``bench_flow.TAG``, ``TAG2``); [] on failure."""
    proc = run(cmd, capture_output=True, text=True)
    rows = []
    for line in proc.stdout.splitlines():
        for tag in (bench_flow.TAG, TAG2):
            if line.startswith(tag):
                rows.append(json.loads(line[len(tag):]))
    if proc.returncode != 0 or not rows:
        print(f"failed (exit {proc.returncode}): {shlex.join(cmd)}\n{(proc.stdout + proc.stderr)[-2000:]}",
              file=sys.stderr)
        return []
    return rows


def step_row(n: int, k: int, steps: int, warm: int, extra=()) -> dict | None:
    """One step-split measurement (``--step-worker`` on k ranks); None if it failed.  Times in s
    per step (bench_flow's keys), ``rss`` peak resident memory of all ranks [bytes]."""
    rows = run_tagged(mpirun_cmd(k, os.path.abspath(__file__), "--step-worker", n, steps, warm, *extra))
    return {**rows[0], **rows[1]} if len(rows) >= 2 else None


def steps_for(n: int, quick: bool) -> tuple[int, int]:
    """(timed, warm-up) steps: few at large N, where one step costs seconds."""
    if n >= 1024:
        return 3, 2
    if n >= 512:
        return 4, 2
    return (8, 2) if n >= 256 else (15, 3)


def percolation_run(n: int, ranks: int, step_rule: str) -> dict | None:
    """The reference case at N x N to percolation through the CLI: its steps, own wall time
    (``series/wall_time``) and the process's [s]; None if it failed."""
    out = tempfile.mkdtemp(prefix=f"hmpnm_perc_{n}_")
    solver = set_args(BATCHED_SOLVER) if step_rule == "batched" else []
    cmd = cli_cmd(ranks, "run", "runs/reference.toml", "--set", f"lattice.n={n}", "--set", "output.progress_seconds=0",
                  "--set", f"run.step_rule={step_rule}", *solver, "--output", out)
    t = time.perf_counter()
    proc = run(cmd, capture_output=True, text=True)
    wall_proc = time.perf_counter() - t
    if proc.returncode != 0:
        print(f"failed: {shlex.join(cmd)}\n{(proc.stdout + proc.stderr)[-2000:]}", file=sys.stderr)
        return None
    r = read_run(out)
    shutil.rmtree(out, ignore_errors=True)
    return dict(n=n, ranks=ranks, rule=step_rule, steps=int(r["series"]["step"][-1]),
                wall=float(r["series"]["wall_time"][-1]), wall_process=wall_proc,
                percolated=bool(r["attrs"].get("percolated", False)))


def large_run(directory: str) -> dict | None:
    """Steps, saturation, own wall time and parts of a large batched run of
    scripts/large_domain.py (not redone here: it takes hours), read from its run.h5, which may be
    open for writing by the run itself; None if there is none.  Also its series of steps,
    saturation and own wall time (``curve``), for :func:`middle_window`."""
    if not os.path.exists(os.path.join(directory, "run.h5")):
        return None
    try:
        r = read_run(directory)
        n = int(r["config"]["lattice"]["n"])
        steps, wall, sat = r["series"]["step"], r["series"]["wall_time"], r["series"]["saturation"]
        out = dict(n=n, steps=int(steps[-1]), wall=float(wall[-1]),
                   percolated=bool(r["attrs"].get("percolated", False)),
                   saturation=float(sat[-1]), curve=(steps, sat, wall))
    except (OSError, KeyError, IndexError):
        return None
    import large_domain                        # its log's parts, read as its document reads them
    log_path = os.path.join(os.path.dirname(os.path.abspath(directory)), f"n{n}.log")
    out["parts"] = max(1, len(large_domain.parts_of(log_path)))
    return out


def middle_window(run: dict, whole: dict, width: int = 1000) -> dict | None:
    """Where the middle of a run still in progress lies, and what its steps there cost.

    A run's total steps are projected from a smaller run that reached percolation (``whole``): both
    fill the lattice along nearly the same saturation curve, the steps stretched by a factor, the
    ratio of the steps each took to reach a saturation (N = 1024 against 512: 2.78 at S = 0.05,
    2.82 at S = 0.10).  The middle is half the projected total, and the window is the ``width``
    steps centred on it.  The stretch drifts a little along a run (N = 512 against 256: 2.56 at
    S = 0.05, 2.79 at S = 0.5), so it is taken at the saturation the run has at the window's
    centre once it is past it (a fixed point, found in a few passes): from then on the window barely
    moves as the run goes on (N = 512 from 256: steps 2564-3564 or 2566-3566, computed at any step
    past 3700).  If the run has got past the window, the window's own wall time
    per step times the projected total is the estimate of the whole run (the steps' cost grows
    along a run, so the first steps would give far too little).  The smaller run's percolation
    saturation is a little higher (0.572 at N = 256, 0.535 at 512), so the total tends high.

    Keys: stretch, total (projected steps), centre, window (first, last step), reached (bool);
    with ``reached``: per_step [s per step], whole_run [s].  None when the run has reached a
    saturation the smaller run never had (nothing to project from)."""
    import numpy as np
    steps, sat, wall = run["curve"]
    w_steps, w_sat = whole["curve"][:2]
    if len(steps) < 2 or sat[-1] > w_sat[-1]:
        return None

    def stretch_at(k):                  # k: index into the run's series
        at = int(np.searchsorted(w_sat, sat[k]))     # the smaller run's first step at that saturation
        return float(steps[k]) / float(w_steps[at])

    k = len(steps) - 1
    for _ in range(8):
        stretch = stretch_at(k)
        total = stretch * float(w_steps[-1])
        centre = int(round(total / 2))
        k_new = min(int(np.searchsorted(steps, centre)), len(steps) - 1)
        if k_new == k:
            break
        k = k_new
    first = max(centre - width // 2, int(steps[0]))
    last = first + width
    out = dict(stretch=stretch, total=total, centre=centre, window=(first, last), reached=bool(steps[-1] >= last))
    if out["reached"]:
        i, j = np.searchsorted(steps, [first, last])
        out["per_step"] = float(wall[j] - wall[i]) / float(steps[j] - steps[i])
        out["whole_run"] = out["per_step"] * total
    return out


def restart_memory(directory: str, steps: int = 3, ranks: int = 2) -> dict | None:
    """Peak resident memory of all ranks [bytes] over ``steps`` steps restarted from the newest
    checkpoint of a large run (the real run's late state: its open set, trapped clusters and
    preconditioner, and what a restart loads), as the job itself reports it; None without a
    checkpoint.  Written into a scratch directory: the run's own directory is not touched."""
    # The newest whole one: a live run renames a checkpoint into place before writing its digest.
    ckpts = [c for c in sorted(glob.glob(os.path.join(directory, "checkpoints", "ckpt_*.h5")))
             if os.path.isfile(c + ".sha256")]
    if not ckpts:
        return None
    ckpt = ckpts[-1]
    step = int(re.search(r"ckpt_(\d+)\.h5$", ckpt).group(1))
    with tempfile.TemporaryDirectory() as tmp:
        cmd = cli_cmd(ranks, "run", "--restart", ckpt, "--output", os.path.join(tmp, "run"),
                      "--set", f"run.max_steps={step + steps}", "--set", "checkpoint.at_end=false",
                      "--set", "checkpoint.every_seconds=0")
        proc = run(cmd, capture_output=True, text=True)
    m = re.search(r"peak memory (\d+) MiB", proc.stdout)
    if "nothing to do" in proc.stdout:
        return None                              # the run has finished: its own peak is in run.h5
    if proc.returncode != 0 or not m:
        print(f"restart memory: {' '.join(cmd)} failed:\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}", file=sys.stderr)
        return None
    n = int(re.search(r"(\d+) x \d+ pores", proc.stdout).group(1))
    return dict(n=n, step=step, steps=steps, ranks=ranks, rss=int(m.group(1)) * 2**20)


def environment(argv: list[str]) -> dict:
    """The machine and the software the measurements ran on, and the load average at the start."""
    # PETSc is not imported here: an MPI-initialised driver would break the mpirun children.
    pv = run(python_cmd("-c", "from petsc4py import PETSc; print('.'.join(map(str, PETSc.Sys.getVersion())))"),
             capture_output=True, text=True).stdout.strip()
    return dict(cmdline=shlex.join(["/usr/bin/python3", "scripts/bench.py"] + argv),
                processor=platform.processor() or platform.machine(), nproc=os.cpu_count(),
                release=platform.release(), python=platform.python_version(), executable=PYTHON, petsc=pv,
                mpirun=" ".join(MPIRUN), load_start=list(os.getloadavg()))


def measure_split(m: dict, save) -> None:
    """Part 1: the step split for every N and rank count, then the batched step at the largest N
    on 2 ranks (what a long run pays per step)."""
    split = m["split"] = []
    for n in m["sizes"]:
        steps, warm = steps_for(n, m["quick"])
        for k in sorted(m["ranks"]):
            load = os.getloadavg()[0]          # the 1-minute load just before the case
            split.append(dict(n=n, k=k, steps=steps, load=load, row=step_row(n, k, steps, warm)))
            log(f"step split N = {n} on {k} rank(s): {'failed' if split[-1]['row'] is None else 'done'}")
            save()
    nb = max(m["sizes"])
    m["batched_step"] = None
    if m["batched_sizes"] and 2 in m["ranks"]:
        steps, warm = steps_for(nb, m["quick"])
        m["batched_step"] = step_row(nb, 2, steps, warm, ["--rule", "batched"])
    save()


def measure_dim3(m: dict, save) -> None:
    """Part 1b: the step split of the cubic lattice."""
    split3 = m["split3"] = []
    for n in m["dim3_sizes"]:
        steps, warm = (4, 2) if n >= 128 else (10, 2)
        for k in sorted(m["ranks"]):
            split3.append(dict(n=n, k=k, steps=steps, row=step_row(n, k, steps, warm, ["--dim", "3"])))
            log(f"3D step split N = {n} on {k} rank(s): {'failed' if split3[-1]['row'] is None else 'done'}")
    save()


def measure_solver(m: dict, pyamg_path: str, save) -> None:
    """Part 2: the pressure solve of one step (1 rank), PETSc against spsolve and pyamg."""
    m["solver"] = []
    for n in m["solver_sizes"]:
        rows = run_tagged(python_cmd(os.path.abspath(__file__), "--solver-worker", n, 3, "--pyamg-path", pyamg_path))
        m["solver"].append(dict(n=n, row=rows[0] if rows else None))
        log(f"pressure solve N = {n}: {'done' if rows else 'failed'}")
    save()


def measure_percolation(m: dict, save) -> None:
    """Part 3: the reference case to percolation (2 ranks) for every size and step rule, and at
    N = 50 on 1 rank."""
    m["perc"] = []
    for rule in m["rules"]:
        for n in (m["perc_sizes"] if rule == "event" else m["batched_sizes"]):
            m["perc"].append(dict(n=n, rule=rule, row=percolation_run(n, 2, rule)))
            log(f"to percolation N = {n} ({rule}): {'failed' if m['perc'][-1]['row'] is None else 'done'}")
    m["ref1"] = percolation_run(50, 1, "event")
    save()


def measure_large(m: dict, args, save) -> None:
    """The large runs of scripts/large_domain.py (read, not rerun), where the middle of the one in
    progress lies, the late memory of the real run (not with --quick)."""
    large = large_run(args.large_run)
    m["late"] = None if args.quick else restart_memory(args.mid_run)
    mid = large_run(args.mid_run)
    small = large_run(args.small_run) if large and large["percolated"] else None
    whole = large if large and large["percolated"] else None
    m["mid_window"] = middle_window(mid, whole) if mid and not mid["percolated"] and whole else None
    # The method's own check: the same estimate for the large run, which did finish.
    m["large_window"] = middle_window(large, small) if small and small["percolated"] else None
    for r in (large, mid, small):
        if r:
            del r["curve"]                  # the series: the windows above are what is kept of them
    m.update(large=large, mid=mid, small=small, mid_run=os.path.relpath(args.mid_run, ROOT))
    save()


def measure(args) -> dict:
    """Every measurement of the report, saved to ``args.json`` (and the document rewritten) after
    each part."""
    m = dict(quick=args.quick, ranks=args.ranks,
             sizes=args.sizes or ([64, 128, 256] if args.quick else [64, 128, 256, 512, 1024]),
             solver_sizes=args.solver_sizes or ([128, 256] if args.quick else [256, 512, 1024]),
             perc_sizes=args.perc_sizes or ([16, 24, 32] if args.quick else [16, 24, 32, 50, 64]),
             batched_sizes=(args.batched_sizes if args.batched_sizes is not None
                            else ([32, 64] if args.quick else [32, 64, 128, 256])),
             dim3_sizes=args.dim3_sizes if args.dim3_sizes is not None else ([16, 32] if args.quick else [64, 128]))
    m["rules"] = ["event"] + (["batched"] if m["batched_sizes"] else [])
    t_start = time.perf_counter()
    m["environment"] = environment(sys.argv[1:])

    def save():
        save_json(args.json, m)
        write_doc(args.out, render(m), quiet=True)
    save()
    measure_split(m, save)
    if m["dim3_sizes"]:
        measure_dim3(m, save)
    measure_solver(m, args.pyamg_path, save)
    measure_percolation(m, save)
    measure_large(m, args, save)
    m["end"] = dict(wall=time.perf_counter() - t_start, load=list(os.getloadavg()))
    save()
    return m


def fit(xs, ys):
    """(k, c) of log y = k log x + c."""
    import numpy as np
    k, c = np.polyfit(np.log(xs), np.log(ys), 1)
    return float(k), float(c)


# ------------------------------------------------------------------------------------------ the document
def render(m: dict, figdir: str | None = None) -> list[str]:
    """The report's lines from the measurements (as far as they go: a part not measured yet ends
    it); ``figdir``: where figures/scaling.png is drawn (None: not drawn)."""
    lines = header_lines(m)
    if "split" not in m:
        return lines
    lines += split_lines(m)
    if m["dim3_sizes"] and "split3" in m:
        lines += dim3_lines(m)
    if "solver" not in m:
        return lines
    lines += solver_lines(m)
    if "perc" not in m:
        return lines
    perc_text, est = percolation_lines(m, figdir)
    lines += perc_text
    if "large" not in m:
        return lines
    lines += target_lines(m, est)
    if "end" in m:
        lines += footer_lines(m)
    return lines


def header_lines(m: dict) -> list[str]:
    e = m["environment"]
    load0 = e["load_start"]
    return ["# Performance", "",
            f"Generated by `{e['cmdline']}` (the numbers below are from one run of that command; no timing is "
            f"asserted anywhere).", "",
            f"Machine: {e['processor']}, `nproc` = {e['nproc']}, Linux {e['release']}, Python {e['python']} "
            f"({e['executable']}), PETSc {e['petsc']}, MPI via `{e['mpirun']} -n K`.", "",
            f"Load average at the start: {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f} (1/5/15 min). "
            f"A load above `nproc` means other processes competed for the cores during the run: all "
            f"times are then pessimistic, the 2-rank ones most (each rank wants a whole core). The "
            f"'load' column gives the 1-minute load average just before each case.", ""]


def phase_cells(r: dict, steps: int, base: dict | None, compare: bool) -> tuple[list[str], str]:
    """The table cells steps .. other of a step-split row, and its speedup against ``base``."""
    ms = {key: 1e3 * r[key] for key in (*bench_flow.PHASES, "mech", "total", "output")}
    other = ms["total"] - sum(ms[key] for key in (*bench_flow.PHASES, "mech"))
    speedup = f"{base['total'] / r['total']:.2f}" if base and compare else "-"
    cells = [f"{steps}{'*' if r['percolated'] else ''}", f"{ms['assembly']:.1f}", f"{ms['ksp']:.1f}",
             f"{r['as_it']:.2f}", f"{r['ksp_it']:.1f}", f"{ms['invasion']:.1f}", f"{ms['trapping']:.1f}",
             f"{ms['mech']:.1f}", f"{ms['output']:.2f}", f"{other:.1f}"]
    return cells, speedup


def by_case(entries: list[dict]) -> dict:
    """{(N, ranks): row} of the measured cases, in the order they were measured."""
    return {(e["n"], e["k"]): e["row"] for e in entries if e["row"] is not None}


def split_rows(entries: list[dict], k0: int, lead, tail) -> list[list]:
    """Table rows of step-split cases: ``lead(e)`` cells, then steps .. other, then ``tail(e, r,
    speedup)`` cells; a failed case is its lead cells and 'failed'."""
    done, rows = by_case(entries), []
    for e in entries:
        r = e["row"]
        if r is None:
            rows.append([*lead(e), "failed"])
            continue
        cells, sp_ = phase_cells(r, e["steps"], done.get((e["n"], k0)), e["k"] != k0)
        rows.append([*lead(e), *cells, *tail(e, r, sp_)])
    return rows


def split_lines(m: dict) -> list[str]:
    """Part 1: the step-split table, and the batched step at the largest N."""
    split = by_case(m["split"])

    def tail(e, r, sp_):
        n, sps = e["n"], 1 / r["total"]
        return [f"{1e3 * r['total']:.1f}", f"{sps:.2f}", f"{n * n * sps:.3g}", sp_, f"{r['rss'] / 2**20:.0f}",
                f"{r['rss'] / n**2:.0f}", f"{e['load']:.1f}"]
    rows = split_rows(m["split"], min(m["ranks"]), lambda e: [e["n"], e["k"]], tail)
    pcs = sorted({r.get("pc", "?") for r in split.values()})
    lines = ["## 1. Per-step cost split (reference case, mechanics on, no output during timed steps)", "",
             "ms per step, maximum over ranks (PETSc log events, see `scripts/bench_flow.py`). "
             "assembly and ksp cover all active-set iterations of a step (AS it = their mean count, "
             "KSP it = flow CG iterations per step). output = one `Writer.snapshot` measured after the "
             "timed steps / `output.every` (100). other = total - the columns before it except output. "
             "pore-upd/s = N^2 x steps/s. RSS = peak resident memory summed over ranks.", "",
             *markdown_table(["N", "ranks", "steps", "assembly", "ksp", "AS it", "KSP it", "invasion", "trapping",
                              "mech", "output", "other", "total", "steps/s", "pore-upd/s", "speedup", "RSS MB",
                              "B/pore", "load"], rows), "",
             "steps: timed steps (after 2-3 untimed warm-up steps that include the first preconditioner "
             f"set-up; pressure preconditioner {', '.join(pcs)}); '*' = percolated during timing. "
             "speedup = total(1 rank) / total(this row).", ""]
    b = m.get("batched_step")
    if b:
        lines += [f"Batched step (`run.step_rule = \"batched\"`, theta = 0.1, {', '.join(BATCHED_SOLVER)}) at "
                  f"N = {max(m['sizes'])} on 2 ranks, the "
                  f"same warm-up and timing: {1e3 * b['total']:.0f} ms per step (assembly "
                  f"{1e3 * b['assembly']:.0f}, ksp {1e3 * b['ksp']:.0f}, mech {1e3 * b['mech']:.0f}), "
                  f"{b['as_it']:.2f} active-set solves and {b['filled']:.1f} pores filled per step.", ""]
    return lines + [""]


def dim3_lines(m: dict) -> list[str]:
    """Part 1b: the step split of the cubic lattice and its memory per pore."""
    split3 = by_case(m["split3"])
    rows = split_rows(m["split3"], min(m["ranks"]), lambda e: [e["n"], e["n"] ** 3, e["k"]],
                      lambda e, r, sp_: [f"{1e3 * r['total']:.1f}", sp_, f"{r['rss'] / 2**20:.0f}",
                                         f"{r['rss'] / e['n']**3:.0f}"])
    lines = ["## 1b. The cubic lattice (docs/model.md section 13): the coupled step in 3D", "",
             "The same measurement with `lattice.dim = 3` (runs/reference_3d.toml's physics, event step, "
             "N^3 pores, (N+1)^3 grains with 3 unknowns each): ms per step, maximum over ranks, after the "
             "same warm-up. B/pore = peak resident memory of all ranks / N^3.", "",
             *markdown_table(["N", "pores", "ranks", "steps", "assembly", "ksp", "AS it", "KSP it", "invasion",
                              "trapping", "mech", "output", "other", "total", "speedup", "RSS MB", "B/pore"], rows),
             ""]
    if split3:
        big = max(split3)
        r = split3[big]
        lines += [f"Memory per pore at N = {big[0]} on {big[1]} rank(s): {r['rss'] / big[0] ** 3:.0f} B (all ranks, "
                  f"peak over a whole step, the fixed ~100 MB per process of Python, PETSc and MPI included); "
                  f"one double-precision snapshot is {8 * (2 + 3 + 3 + 3)} B per pore, {4 * (2 + 3 + 3 + 3)} in "
                  f"single precision (saturation, pressure and 3 apertures per pore; 3 displacement "
                  f"components and 3 contractions per node).", ""]
    return lines


def solver_lines(m: dict) -> list[str]:
    """Part 2: PETSc against spsolve and pyamg on one step's pressure system."""
    rows, solver, pyamg_note = [], {}, None
    f = (lambda v: f"{v:.3g}" if v is not None else "n/a")
    for e in m["solver"]:
        n, r = e["n"], e["row"]
        if r is None:
            rows.append([n, "failed"])
            continue
        solver[n] = r
        pa = r.get("pyamg")
        if pa is None:
            pyamg_note = r.get("pyamg_error")
        rows.append([n, r["unknowns"], r["nnz"], r.get("pc", "?"), f"{r['petsc_setup_solve']:.3f}",
                     f"{r['petsc_resolve']:.3f}", r["petsc_its"], f"{r['spsolve']:.3f}", f(pa),
                     r.get("pyamg_its", "n/a"), f"{r['spsolve'] / r['petsc_setup_solve']:.1f}",
                     f"{r['spsolve'] / r['petsc_resolve']:.1f}",
                     f(pa / r["petsc_setup_solve"] if pa else None), f"{r['petsc_reldiff']:.1e}",
                     f(r.get("pyamg_reldiff"))])
    lines = ["## 2. Pressure solve of one step: PETSc CG + multigrid vs scipy spsolve vs pyamg (1 rank)", "",
             "Matrix and right-hand side of the last assembled pressure system after 3 steps of the "
             "reference case. PETSc: a fresh KSP from `PressureKSP._make` (pressure_ksp.py) (CG and the default "
             "preconditioner of `solver.flow_pc`, named in the 'PC' column, zero initial guess): "
             "'setup+solve' includes the preconditioner set-up, 're-solve' reuses it (as the step loop does). pyamg: `smoothed_aggregation_solver(A).solve(b, tol=rtol, "
             "accel='cg')`, setup included. reldiff = ||x - x_spsolve|| / ||x_spsolve||. Ratios are "
             "spsolve (or pyamg) time / PETSc time, all measured in the same process.", "",
             *markdown_table(["N", "unknowns", "nnz", "PC", "PETSc setup+solve s", "PETSc re-solve s", "KSP it",
                              "spsolve s", "pyamg s", "pyamg it", "spsolve/PETSc(setup)", "spsolve/PETSc(re-solve)",
                              "pyamg/PETSc(setup)", "PETSc reldiff", "pyamg reldiff"], rows), ""]
    if pyamg_note:
        lines.append(f"pyamg could not be imported ({pyamg_note}); its columns are n/a.")
    elif solver:
        v = next(iter(solver.values())).get("pyamg_version")
        lines.append(f"pyamg {v} was installed for the benchmark only (`pip install --no-deps --target "
                     f"/tmp/pyamg_site pyamg==5.0.1`; Debian has no python3-pyamg, and newer pyamg needs a newer "
                     f"scipy than Debian's).")
    return lines + [""]


def percolation_fits(m: dict) -> tuple[dict, dict]:
    """Power-law fits of steps and wall time to percolation against N per step rule (from the
    runs that percolated, two at least), and the estimates at N = 1024: steps, wall time from the
    fit and, where the N = 1024 step was measured on 2 ranks, steps x that step's cost [s]."""
    perc = [e["row"] for e in m["perc"] if e["row"] is not None]
    split = by_case(m["split"])
    fits = {}
    for rule in m["rules"]:
        pr = [r for r in perc if r["rule"] == rule and r["percolated"]]
        if len(pr) >= 2:
            ns = [r["n"] for r in pr]
            fits[rule] = dict(steps=fit(ns, [r["steps"] for r in pr]), wall=fit(ns, [r["wall"] for r in pr]))
    est = {}
    for rule, fr in fits.items():
        (ks, cs), (kw, cw) = fr["steps"], fr["wall"]
        est[rule] = dict(steps=math.exp(cs) * 1024 ** ks, wall_fit=math.exp(cw) * 1024 ** kw)
        b = m.get("batched_step")
        step = (b if rule == "batched" and b and b["n"] == 1024 else split.get((1024, 2)) if rule == "event" else None)
        if step:
            est[rule].update(wall_step=est[rule]["steps"] * step["total"], step=step["total"])
    return fits, est


def percolation_lines(m: dict, figdir: str | None) -> tuple[list[str], dict]:
    """Part 3: steps and wall time to percolation against N, the fits and the figure."""
    rows = []
    for e in m["perc"]:
        r = e["row"]
        rows.append([e["n"], e["rule"], "failed"] if r is None else
                    [r["n"], r["rule"], r["steps"], f"{r['wall']:.1f}", f"{r['wall_process']:.1f}", r["percolated"]])
    lines = ["## 3. Steps to percolation and wall time against N (reference case, 2 ranks)", "",
             "Full runs `mpirun -n 2 /usr/bin/python3 -m hmpnm_petsc.cli run runs/reference.toml --set "
             "lattice.n=N --set output.progress_seconds=0 --output DIR` (output every 100 steps on; the batched "
             "rows with `--set run.step_rule=batched` and the batched step's loose solves, "
             f"{', '.join('`' + s + '`' for s in BATCHED_SOLVER)}: docs/model.md section 3), "
             "steps and wall time read from the last row of `DIR/run.h5` series (`step`, `wall_time`).", "",
             *markdown_table(["N", "step rule", "steps", "wall s (series)", "process s", "percolated"], rows), ""]
    ref1 = m["ref1"]
    if ref1:
        lines += [f"The reference case (N = 50, event step) on 1 rank: {ref1['steps']} steps in {ref1['wall']:.1f} s "
                  f"({1e3 * ref1['wall'] / ref1['steps']:.1f} ms per step).", ""]
    fits, est = percolation_fits(m)
    for rule, fr in fits.items():
        (ks, _), (kw, _) = fr["steps"], fr["wall"]
        e = est[rule]
        lines.append(f"Fit ({rule}): steps ~ N^{ks:.2f}, wall ~ N^{kw:.2f}; extrapolated to N = 1024: "
                     f"{e['steps']:.3g} steps, {e['wall_fit'] / 3600:.3g} h from the wall-time fit.")
        if "wall_step" in e:
            lines.append(f"  From the measured N = 1024 {rule} step on 2 ranks ({e['step']:.2f} s/step, "
                         f"early steps) x {e['steps']:.3g} steps: {e['wall_step'] / 3600:.3g} h.")
        lines.append("")
    if fits:
        try:
            if figdir is not None:
                scaling_figure(m, fits, os.path.join(figdir, "scaling.png"))
            lines += ["![steps and wall time to percolation against N](figures/scaling.png)", ""]
        except Exception as exc:  # noqa: BLE001 - the plot is optional
            lines.append(f"(plot failed: {exc})")
    return lines, est


def scaling_figure(m: dict, fits: dict, path: str) -> None:
    """Steps and wall time to percolation against N with the fits, log-log."""
    import numpy as np
    plt = pyplot()
    perc = [e["row"] for e in m["perc"] if e["row"] is not None]
    fig, ax = plt.subplots(1, 2, figsize=(8, 3.2), dpi=80)
    for rule in fits:
        pr = [r for r in perc if r["rule"] == rule and r["percolated"]]
        ns = np.array([r["n"] for r in pr], dtype=float)
        grid = np.geomspace(ns.min(), 1024, 50)
        for a, key, lab in ((ax[0], "steps", "steps"), (ax[1], "wall", "wall time [s]")):
            k, c = fits[rule][key]
            a.loglog(ns, [r[key] for r in pr], "o", label=f"{rule}")
            a.loglog(grid, np.exp(c) * grid ** k, "--", label=f"fit N^{k:.2f}")
            a.set_xlabel("N"); a.set_ylabel(lab); a.legend(fontsize=7)
    fig.suptitle("reference case to percolation, 2 ranks", fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------------------------ checking
def target(name: str, value: str, ok: bool | None) -> list:
    """A row of the targets table: reached yes/no, or n/a where it was not measured (None)."""
    return [name, value, "n/a (not measured)" if ok is None else ("yes" if ok else "no")]


def step_targets(m: dict) -> list[list]:
    """The targets on the step: pressure solve and coupled step at N = 1024, speedup, memory."""
    split = by_case(m["split"])
    solver = {e["n"]: e["row"] for e in m["solver"] if e["row"] is not None}
    rows = []
    nmax = max(solver) if solver else None
    s1024 = solver.get(1024)
    for kk in (1, 2):
        r = split.get((1024, kk))
        if r:
            rows.append(target(f"pressure solve (assembly+ksp) at N=1024 < 0.5 s per step, {kk} rank(s)",
                               f"{r['ksp']:.2f} s ksp + {r['assembly']:.2f} s assembly", r["ksp"] + r["assembly"] < 0.5))
    rows.append(target("pressure solve >= 10x faster than spsolve (N=1024, setup included)",
                       f"{s1024['spsolve'] / s1024['petsc_setup_solve']:.1f}x (re-solve {s1024['spsolve'] / s1024['petsc_resolve']:.1f}x)"
                       if s1024 else f"largest N measured: {nmax}",
                       s1024['spsolve'] / s1024['petsc_setup_solve'] >= 10 if s1024 else None))
    r2 = split.get((1024, 2))
    rows.append(target("coupled step at N=1024 < 1.5 s on 2 ranks", f"{r2['total']:.2f} s" if r2 else "-",
                       r2["total"] < 1.5 if r2 else None))
    for n in m["sizes"]:
        if n >= 512 and (n, 1) in split and (n, 2) in split:
            s = split[(n, 1)]["total"] / split[(n, 2)]["total"]
            rows.append(target(f"2 ranks >= 1.6x faster than 1 at N={n}", f"{s:.2f}x", s >= 1.6))
    if r2 or (1024, 1) in split:
        rr = r2 or split[(1024, 1)]
        rows.append(target(f"<= 2 KB memory per pore at N=1024 (all ranks, {rr['ranks']} rank(s))",
                           f"{rr['rss'] / 1024**2:.0f} B/pore", rr["rss"] / 1024**2 <= 2048))
    late = m["late"]
    if late:
        rows.append(target(f"<= 2 KB memory per pore at N={late['n']} late in the real run (all ranks, {late['ranks']} "
                           f"rank(s), {late['steps']} steps restarted from its step {late['step']}, the restart included)",
                           f"{late['rss'] / late['n'] ** 2:.0f} B/pore", late["rss"] / late["n"] ** 2 <= 2048))
    return rows


def run_targets(m: dict, est: dict) -> list[list]:
    """The targets on whole runs: the reference case, the large runs, the 1024 x 1024 estimates."""
    rows = []
    perc = [e["row"] for e in m["perc"] if e["row"] is not None]
    ref = [r for r in perc if r["n"] == 50 and r["rule"] == "event"]
    ref1, large = m["ref1"], m["large"]
    rows.append(target("reference case (50x50) to percolation < 20 s (2 ranks)",
                       f"{ref[0]['wall']:.1f} s ({ref[0]['steps']} steps)" if ref else "-",
                       ref[0]["wall"] < 20 if ref else None))
    rows.append(target("reference case (50x50) to percolation < 3 s (1 rank)",
                       f"{ref1['wall']:.1f} s ({ref1['steps']} steps, {1e3 * ref1['wall'] / ref1['steps']:.1f} ms per step)"
                       if ref1 else "-", ref1["wall"] < 3 if ref1 else None))
    if large:
        rows.append(target(f"coupled {large['n']}x{large['n']} to percolation < 30 min on 2 ranks (measured whole run, "
                           f"{large['parts']} parts: docs/large-domain.md)",
                           f"{large['wall'] / 60:.0f} min ({large['steps']} steps{'' if large['percolated'] else ', not yet percolated'})",
                           large["wall"] < 1800 if large["percolated"] else None))
    for rule in ("batched", "event"):
        e = est.get(rule)
        if e:
            # Only steps x the measured N = 1024 step counts: the wall-time fit of small lattices is
            # dominated by per-step Python overhead and extrapolates far too low.
            w = e.get("wall_step")
            rows.append(target(f"coupled 1024x1024 to percolation < 2 h on 2 ranks ({rule} step; estimate, not run)",
                               f"~{w / 3600:.2g} h ({e['steps']:.3g} steps x measured step cost)" if w
                               else f"wall-time fit only: ~{e['wall_fit'] / 3600:.2g} h", w < 7200 if w else None))
    mid = m["mid"]
    if mid:
        rows.append(mid_target(mid, m["mid_window"], large, m["mid_run"]))
    return rows


def mid_target(mid: dict, w: dict | None, large: dict | None, mid_run: str) -> list:
    """The real 1024 x 1024 run: its own wall time if it finished, else the estimate from its middle."""
    name = f"coupled {mid['n']}x{mid['n']} to percolation < 2 h on 2 ranks (the real run, {mid_run})"
    if mid["percolated"]:
        return target(name, f"{mid['wall'] / 3600:.2g} h ({mid['steps']} steps, whole run)", mid["wall"] < 7200)
    if w and w["reached"]:
        a, b = w["window"]
        return target(name, f"~{w['whole_run'] / 3600:.2g} h: steps {a}-{b}, around the middle of the "
                             f"~{w['total']:.3g} steps projected from the N = {large['n']} run, "
                             f"{w['per_step']:.2f} s per step (own wall time); the run is at step {mid['steps']}",
                      w["whole_run"] < 7200)
    where = (f"; its middle, steps {w['window'][0]}-{w['window'][1]} of ~{w['total']:.3g} projected "
             f"from the N = {large['n']} run, not reached yet") if w else ""
    return target(name, f"in progress at step {mid['steps']}, S = {mid['saturation']:.3f} (own wall time "
                        f"{mid['wall'] / 3600:.1f} h){where}", None)


def target_lines(m: dict, est: dict) -> list[str]:
    """The targets table, and the middle-of-the-run estimate checked on the finished large run."""
    lines = ["## Targets", "", *markdown_table(["target", "measured", "reached"],
                                              step_targets(m) + run_targets(m, est))]
    w, large, small = m["large_window"], m["large"], m["small"]
    if w and w["reached"]:
        a, b = w["window"]
        cost = w["per_step"] / (large["wall"] / large["steps"])
        lines += ["", f"The estimate from the middle, checked on the N = {large['n']} run, which finished: its total "
                  f"projected from the N = {small['n']} run, {w['total']:.0f} steps (it took {large['steps']}: "
                  f"x {w['total'] / large['steps']:.2f}), its steps {a}-{b} at {w['per_step']:.2f} s per step "
                  f"(its average {large['wall'] / large['steps']:.2f} s: x {cost:.2f}), {w['whole_run'] / 3600:.2f} h "
                  f"against the {large['wall'] / 3600:.2f} h it took (x {w['whole_run'] / large['wall']:.2f})."]
    return lines + [""]


def footer_lines(m: dict) -> list[str]:
    load1 = m["end"]["load"]
    return [f"Total wall time of this benchmark: {m['end']['wall']:.0f} s; load average at "
            f"the end {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f}.", "",
            "Notes written by hand on these figures (what made the step faster, where the targets stand, "
            "how far this machine's timings spread): [performance-notes.md](performance-notes.md)."]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes only (a few minutes)")
    p.add_argument("--sizes", type=int, nargs="+", help="step-split sizes (default 64..1024)")
    p.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    p.add_argument("--solver-sizes", type=int, nargs="+", help="solver comparison sizes")
    p.add_argument("--perc-sizes", type=int, nargs="+", help="percolation-run sizes")
    p.add_argument("--batched-sizes", type=int, nargs="*",
                   help="percolation-run sizes with run.step_rule=batched (default 32..256; none: skip)")
    p.add_argument("--pyamg-path", default=os.environ.get("PYAMG_PATH", "/tmp/pyamg_site"),
                   help="extra sys.path entry for pyamg (benchmark-only install)")
    p.add_argument("--out", default=os.path.join(ROOT, "docs", "performance.md"))
    p.add_argument("--json", default=os.path.join(ROOT, "output", "bench", "performance.json"),
                   help="where the measurements are saved (after every part)")
    p.add_argument("--from-json", metavar="FILE", help="write --out from saved measurements instead of measuring")
    p.add_argument("--reread-large", action="store_true",
                   help="with --from-json: read the large runs (--large-run, --mid-run, --small-run) again and "
                        "save them into FILE, e.g. once the large run that was in progress has percolated")
    p.add_argument("--large-run", default=os.path.join(ROOT, "output", "large", "n512"),
                   help="run directory of the large batched run of scripts/large_domain.py (read, not rerun)")
    p.add_argument("--mid-run", default=os.path.join(ROOT, "output", "large", "n1024"),
                   help="run directory of the 1024 x 1024 batched run (read, not rerun): where it stands")
    p.add_argument("--small-run", default=os.path.join(ROOT, "output", "large", "n256"),
                   help="a smaller finished batched run: checks the middle-of-the-run estimate on --large-run")
    p.add_argument("--step-worker", type=int, nargs=3, help=argparse.SUPPRESS)
    p.add_argument("--rule", default="event", help=argparse.SUPPRESS)
    p.add_argument("--dim", type=int, default=2, help=argparse.SUPPRESS)
    p.add_argument("--dim3-sizes", type=int, nargs="*", help="3D step-split sizes (default 64 128)")
    p.add_argument("--solver-worker", type=int, nargs=2, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.reread_large and not args.from_json:
        p.error("--reread-large goes with --from-json (a full measurement reads the large runs anyway)")
    if args.step_worker:
        step_worker(*args.step_worker, rule=args.rule, dim=args.dim)
        return
    if args.solver_worker:
        solver_worker(*args.solver_worker, args.pyamg_path)
        return
    m = load_json(args.from_json) if args.from_json else measure(args)
    if args.from_json and args.reread_large:
        # The large runs are only read (they take hours), so a report measured while one was under
        # way can be brought up to date without measuring the rest again.
        measure_large(m, args, lambda: save_json(args.from_json, m))
    lines = render(m, os.path.join(os.path.dirname(os.path.abspath(args.out)), "figures"))
    print("\n".join(lines))
    write_doc(args.out, lines)


if __name__ == "__main__":
    main()
