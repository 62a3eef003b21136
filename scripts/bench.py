"""Performance report: per-step cost split, solver comparison, memory and scaling to percolation.

Writes ``docs/performance.md`` (and ``docs/figures/scaling.png``) and prints the same tables.
Plain Python (time.perf_counter and PETSc log events); nothing is asserted on timings.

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
"""
from __future__ import annotations

import argparse
import re
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "scripts"))
sys.path.insert(0, ROOT)
import bench_flow  # noqa: E402  (reused: worker, PHASES, MPIRUN, TAG)

TAG2 = "BENCH2_JSON "
OUTPUT_EVERY = 100          # output.every of runs/reference.toml: one snapshot per 100 steps
PY = sys.executable


# ----------------------------------------------------------------------------------------- workers
def step_worker(n: int, steps: int, warmup: int, rule: str = "event", dim: int = 2) -> None:
    """bench_flow.worker plus output cost and peak memory (run under mpirun)."""
    import petsc4py
    petsc4py.init(sys.argv[:1])
    import resource
    from mpi4py import MPI
    sim = bench_flow.worker(n, steps, warmup, False, [], extra=[f"run.step_rule={rule}", f"lattice.dim={dim}"])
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
        import shutil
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


# ------------------------------------------------------------------------------------------ driver
def run_tagged(cmd: list[str], env=None) -> list[dict]:
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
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
    """One step-split measurement (``--step-worker`` on k ranks); None if it failed."""
    rows = run_tagged(bench_flow.MPIRUN + ["-n", str(k), PY, os.path.abspath(__file__), "--step-worker",
                                           str(n), str(steps), str(warm), *extra])
    return {**rows[0], **rows[1]} if len(rows) >= 2 else None


def phase_cells(r: dict, steps: int, base: dict | None, compare: bool) -> tuple[str, str]:
    """The table cells steps .. other of a step-split row, and its speedup against ``base``."""
    ms = {key: 1e3 * r[key] for key in (*bench_flow.PHASES, "mech", "total", "output")}
    other = ms["total"] - sum(ms[key] for key in (*bench_flow.PHASES, "mech"))
    speedup = f"{base['total'] / r['total']:.2f}" if base and compare else "-"
    cells = (f"{steps}{'*' if r['percolated'] else ''} | {ms['assembly']:.1f} | {ms['ksp']:.1f} | "
             f"{r['as_it']:.2f} | {r['ksp_it']:.1f} | {ms['invasion']:.1f} | {ms['trapping']:.1f} | "
             f"{ms['mech']:.1f} | {ms['output']:.2f} | {other:.1f}")
    return cells, speedup


def steps_for(n: int, quick: bool) -> tuple[int, int]:
    """(timed, warm-up) steps: few at large N, where one step costs seconds."""
    if n >= 1024:
        return 3, 2
    if n >= 512:
        return 4, 2
    return (8, 2) if n >= 256 else (15, 3)


def percolation_run(n: int, ranks: int, step_rule: str) -> dict | None:
    import h5py
    out = tempfile.mkdtemp(prefix=f"hmpnm_perc_{n}_")
    cmd = bench_flow.MPIRUN + ["-n", str(ranks), PY, "-m", "hmpnm_petsc.cli", "run", "runs/reference.toml",
                               "--set", f"lattice.n={n}", "--set", "output.progress_seconds=0",
                               "--set", f"run.step_rule={step_rule}", "--output", out]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall_proc = time.perf_counter() - t
    if proc.returncode != 0:
        print(f"failed: {shlex.join(cmd)}\n{(proc.stdout + proc.stderr)[-2000:]}", file=sys.stderr)
        return None
    with h5py.File(os.path.join(out, "run.h5"), "r") as h5:
        steps = int(h5["series/step"][-1])
        wall = float(h5["series/wall_time"][-1])
        perc = bool(h5.attrs.get("percolated", False))
    subprocess.run(["rm", "-rf", out])
    return dict(n=n, ranks=ranks, rule=step_rule, steps=steps, wall=wall, wall_process=wall_proc,
                percolated=perc)


def large_run(directory: str) -> dict | None:
    """Steps, saturation, own wall time and parts of a large batched run of
    scripts/large_domain.py (not redone here: it takes hours), read from its run.h5, which may be
    open for writing by the run itself; None if there is none.  Also its series of steps,
    saturation and own wall time (``curve``), for :func:`middle_window`."""
    import h5py
    path = os.path.join(directory, "run.h5")
    if not os.path.exists(path):
        return None
    try:
        with h5py.File(path, "r", locking=False) as h5:
            n = int(re.search(r"^n = (\d+)", h5.attrs["config"], re.M).group(1))      # [lattice] n
            steps, wall = h5["series/step"][:], h5["series/wall_time"][:]
            sat = h5["series/saturation"][:]
            out = dict(n=n, steps=int(steps[-1]), wall=float(wall[-1]),
                       percolated=bool(h5.attrs.get("percolated", False)),
                       saturation=float(sat[-1]), curve=(steps, sat, wall))
    except (OSError, KeyError, IndexError):
        return None
    import large_domain                        # its log's parts, read as its document reads them
    log = os.path.join(os.path.dirname(os.path.abspath(directory)), f"n{n}.log")
    out["parts"] = max(1, len(large_domain.parts_of(log)))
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
    import glob
    # The newest whole one: a live run renames a checkpoint into place before writing its digest.
    ckpts = [c for c in sorted(glob.glob(os.path.join(directory, "checkpoints", "ckpt_*.h5")))
             if os.path.isfile(c + ".sha256")]
    if not ckpts:
        return None
    ckpt = ckpts[-1]
    step = int(re.search(r"ckpt_(\d+)\.h5$", ckpt).group(1))
    with tempfile.TemporaryDirectory() as tmp:
        cmd = bench_flow.MPIRUN + ["-n", str(ranks), PY, "-m", "hmpnm_petsc.cli", "run", "--restart", ckpt,
                                   "--output", os.path.join(tmp, "run"), "--set", f"run.max_steps={step + steps}",
                                   "--set", "checkpoint.at_end=false", "--set", "checkpoint.every_seconds=0"]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    m = re.search(r"peak memory (\d+) MiB", proc.stdout)
    if "nothing to do" in proc.stdout:
        return None                              # the run has finished: its own peak is in run.h5
    if proc.returncode != 0 or not m:
        print(f"restart memory: {' '.join(cmd)} failed:\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}", file=sys.stderr)
        return None
    n = int(re.search(r"(\d+) x \d+ pores", proc.stdout).group(1))
    return dict(n=n, step=step, steps=steps, ranks=ranks, rss=int(m.group(1)) * 2**20)


def fit(xs, ys):
    import numpy as np
    k, c = np.polyfit(np.log(xs), np.log(ys), 1)
    return float(k), float(c)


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
    if args.step_worker:
        step_worker(*args.step_worker, rule=args.rule, dim=args.dim)
        return
    if args.solver_worker:
        solver_worker(*args.solver_worker, args.pyamg_path)
        return

    sizes = args.sizes or ([64, 128, 256] if args.quick else [64, 128, 256, 512, 1024])
    solver_sizes = args.solver_sizes or ([128, 256] if args.quick else [256, 512, 1024])
    perc_sizes = args.perc_sizes or ([16, 24, 32] if args.quick else [16, 24, 32, 50, 64])
    batched_sizes = (args.batched_sizes if args.batched_sizes is not None
                     else ([32, 64] if args.quick else [32, 64, 128, 256]))
    dim3_sizes = args.dim3_sizes if args.dim3_sizes is not None else ([16, 32] if args.quick else [64, 128])
    t_start = time.perf_counter()
    md: list[str] = []

    os.makedirs(os.path.dirname(args.out), exist_ok=True)

    def emit(line: str = "") -> None:
        """Print and (re)write the report, so an interrupted run leaves its finished parts."""
        print(line, flush=True)
        md.append(line)
        with open(args.out, "w") as fh:
            fh.write("\n".join(md) + "\n")

    def emit_head(head: str) -> None:
        """A markdown table's header row and its separator."""
        emit(head)
        emit("|" + "---|" * (head.count("|") - 1))

    # PETSc is not imported here: an MPI-initialised driver would break the mpirun children.
    pv = subprocess.run([PY, "-c", "from petsc4py import PETSc; print('.'.join(map(str, PETSc.Sys.getVersion())))"],
                        capture_output=True, text=True).stdout.strip()
    cmdline = shlex.join(["/usr/bin/python3", "scripts/bench.py"] + sys.argv[1:])
    emit("# Performance")
    emit()
    emit(f"Generated by `{cmdline}` (the numbers below are from one run of that command; no timing is "
         f"asserted anywhere).")
    emit()
    emit(f"Machine: {platform.processor() or platform.machine()}, `nproc` = {os.cpu_count()}, "
         f"Linux {platform.release()}, Python {platform.python_version()} ({PY}), PETSc {pv}, "
         f"MPI via `{' '.join(bench_flow.MPIRUN)} -n K`.")
    emit()
    load0 = os.getloadavg()
    emit(f"Load average at the start: {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f} (1/5/15 min). "
         f"A load above `nproc` means other processes competed for the cores during the run: all "
         f"times are then pessimistic, the 2-rank ones most (each rank wants a whole core). The "
         f"'load' column gives the 1-minute load average just before each case.")
    emit()

    # ---------------------------------------------------------------- 1. step split
    emit("## 1. Per-step cost split (reference case, mechanics on, no output during timed steps)")
    emit()
    emit("ms per step, maximum over ranks (PETSc log events, see `scripts/bench_flow.py`). "
         "assembly and ksp cover all active-set iterations of a step (AS it = their mean count, "
         "KSP it = flow CG iterations per step). output = one `Writer.snapshot` measured after the "
         "timed steps / `output.every` (100). other = total - the columns before it except output. "
         "pore-upd/s = N^2 x steps/s. RSS = peak resident memory summed over ranks.")
    emit()
    head = ("| N | ranks | steps | assembly | ksp | AS it | KSP it | invasion | trapping | mech | output | "
            "other | total | steps/s | pore-upd/s | speedup | RSS MB | B/pore | load |")
    emit_head(head)
    split = {}
    for n in sizes:
        steps, warm = steps_for(n, args.quick)
        for k in sorted(args.ranks):
            load = os.getloadavg()[0]
            r = step_row(n, k, steps, warm)
            if r is None:
                emit(f"| {n} | {k} | failed |")
                continue
            split[(n, k)] = r
            cells, sp_ = phase_cells(r, steps, split.get((n, min(args.ranks))), k != min(args.ranks))
            sps = 1 / r["total"]
            emit(f"| {n} | {k} | {cells} | {1e3 * r['total']:.1f} | {sps:.2f} | {n * n * sps:.3g} | {sp_} | "
                 f"{r['rss'] / 2**20:.0f} | "
                 f"{r['rss'] / n**2:.0f} | {load:.1f} |")
    emit()
    pcs = sorted({r.get("pc", "?") for r in split.values()})
    emit("steps: timed steps (after 2-3 untimed warm-up steps that include the first preconditioner "
         f"set-up; pressure preconditioner {', '.join(pcs)}); '*' = percolated during timing. "
         "speedup = total(1 rank) / total(this row).")
    emit()
    # The batched step (docs/model.md section 4) at the largest size on 2 ranks: what a long run pays per step.
    nb = max(sizes)
    batched_step = None
    if batched_sizes and 2 in args.ranks:
        steps, warm = steps_for(nb, args.quick)
        rows = run_tagged(bench_flow.MPIRUN + ["-n", "2", PY, os.path.abspath(__file__), "--step-worker",
                                               str(nb), str(steps), str(warm), "--rule", "batched"])
        if len(rows) >= 2:
            batched_step = {**rows[0], **rows[1]}
            b = batched_step
            emit(f"Batched step (`run.step_rule = \"batched\"`, theta = 0.1) at N = {nb} on 2 ranks, the "
                 f"same warm-up and timing: {1e3 * b['total']:.0f} ms per step (assembly "
                 f"{1e3 * b['assembly']:.0f}, ksp {1e3 * b['ksp']:.0f}, mech {1e3 * b['mech']:.0f}), "
                 f"{b['as_it']:.2f} active-set solves and {b['filled']:.1f} pores filled per step.")
            emit()
    emit()

    # ---------------------------------------------------------------- 1b. the cubic lattice
    if dim3_sizes:
        emit("## 1b. The cubic lattice (docs/model.md section 13): the coupled step in 3D")
        emit()
        emit("The same measurement with `lattice.dim = 3` (runs/reference_3d.toml's physics, event step, "
             "N^3 pores, (N+1)^3 grains with 3 unknowns each): ms per step, maximum over ranks, after the "
             "same warm-up. B/pore = peak resident memory of all ranks / N^3.")
        emit()
        head3 = ("| N | pores | ranks | steps | assembly | ksp | AS it | KSP it | invasion | trapping | mech | "
                 "output | other | total | speedup | RSS MB | B/pore |")
        emit_head(head3)
        split3 = {}
        for n in dim3_sizes:
            steps, warm = (4, 2) if n >= 128 else (10, 2)
            for k in sorted(args.ranks):
                r = step_row(n, k, steps, warm, ["--dim", "3"])
                if r is None:
                    emit(f"| {n} | {n ** 3} | {k} | failed |")
                    continue
                split3[(n, k)] = r
                cells, sp_ = phase_cells(r, steps, split3.get((n, min(args.ranks))), k != min(args.ranks))
                emit(f"| {n} | {n ** 3} | {k} | {cells} | "
                     f"{1e3 * r['total']:.1f} | {sp_} | {r['rss'] / 2**20:.0f} | {r['rss'] / n**3:.0f} |")
        emit()
        if split3:
            big = max(split3)
            r = split3[big]
            emit(f"Memory per pore at N = {big[0]} on {big[1]} rank(s): {r['rss'] / big[0] ** 3:.0f} B (all ranks, "
                 f"peak over a whole step, the fixed ~100 MB per process of Python, PETSc and MPI included); "
                 f"one double-precision snapshot is {8 * (2 + 3 + 3 + 3)} B per pore, {4 * (2 + 3 + 3 + 3)} in "
                 f"single precision (saturation, pressure and 3 apertures per pore; 3 displacement "
                 f"components and 3 contractions per node).")
            emit()

    # ---------------------------------------------------------------- 2. solver comparison
    emit("## 2. Pressure solve of one step: PETSc CG + multigrid vs scipy spsolve vs pyamg (1 rank)")
    emit()
    emit("Matrix and right-hand side of the last assembled pressure system after 3 steps of the "
         "reference case. PETSc: a fresh KSP from `PressureKSP._make` (pressure_ksp.py) (CG and the default "
         "preconditioner of `solver.flow_pc`, named in the 'PC' column, zero initial guess): "
         "'setup+solve' includes the preconditioner set-up, 're-solve' reuses it (as the step loop does). pyamg: `smoothed_aggregation_solver(A).solve(b, tol=rtol, "
         "accel='cg')`, setup included. reldiff = ||x - x_spsolve|| / ||x_spsolve||. Ratios are "
         "spsolve (or pyamg) time / PETSc time, all measured in the same process.")
    emit()
    emit_head("| N | unknowns | nnz | PC | PETSc setup+solve s | PETSc re-solve s | KSP it | spsolve s | pyamg s | "
              "pyamg it | spsolve/PETSc(setup) | spsolve/PETSc(re-solve) | pyamg/PETSc(setup) | "
              "PETSc reldiff | pyamg reldiff |")
    solver = {}
    pyamg_note = None
    for n in solver_sizes:
        rows = run_tagged([PY, os.path.abspath(__file__), "--solver-worker", str(n), "3",
                           "--pyamg-path", args.pyamg_path])
        if not rows:
            emit(f"| {n} | failed |")
            continue
        r = rows[0]
        solver[n] = r
        pa = r.get("pyamg")
        if pa is None:
            pyamg_note = r.get("pyamg_error")
        f = (lambda v: f"{v:.3g}" if v is not None else "n/a")
        emit(f"| {n} | {r['unknowns']} | {r['nnz']} | {r.get('pc', '?')} | {r['petsc_setup_solve']:.3f} | "
             f"{r['petsc_resolve']:.3f} | {r['petsc_its']} | {r['spsolve']:.3f} | {f(pa)} | "
             f"{r.get('pyamg_its', 'n/a')} | {r['spsolve'] / r['petsc_setup_solve']:.1f} | "
             f"{r['spsolve'] / r['petsc_resolve']:.1f} | "
             f"{f(pa / r['petsc_setup_solve'] if pa else None)} | {r['petsc_reldiff']:.1e} | "
             f"{f(r.get('pyamg_reldiff'))} |")
    emit()
    if pyamg_note:
        emit(f"pyamg could not be imported ({pyamg_note}); its columns are n/a.")
    elif solver:
        v = next(iter(solver.values())).get("pyamg_version")
        emit(f"pyamg {v} was installed for the benchmark only (`pip install --no-deps --target "
             f"/tmp/pyamg_site pyamg==5.0.1`; Debian has no python3-pyamg, and newer pyamg needs a newer "
             f"scipy than Debian's).")
    emit()

    # ---------------------------------------------------------------- 3. percolation scaling
    emit("## 3. Steps to percolation and wall time against N (reference case, 2 ranks)")
    emit()
    emit("Full runs `mpirun -n 2 /usr/bin/python3 -m hmpnm_petsc.cli run runs/reference.toml --set "
         "lattice.n=N --set output.progress_seconds=0 --output DIR` (output every 100 steps on), "
         "steps and wall time read from the last row of `DIR/run.h5` series (`step`, `wall_time`).")
    emit()
    emit("| N | step rule | steps | wall s (series) | process s | percolated |")
    emit("|---|---|---|---|---|---|")
    perc = []
    rules = ["event"] + (["batched"] if batched_sizes else [])
    for rule in rules:
        for n in (perc_sizes if rule == "event" else batched_sizes):
            r = percolation_run(n, 2, rule)
            if r is None:
                emit(f"| {n} | {rule} | failed |")
                continue
            perc.append(r)
            emit(f"| {n} | {rule} | {r['steps']} | {r['wall']:.1f} | {r['wall_process']:.1f} | "
                 f"{r['percolated']} |")
    emit()
    ref1 = percolation_run(50, 1, "event")
    if ref1:
        emit(f"The reference case (N = 50, event step) on 1 rank: {ref1['steps']} steps in {ref1['wall']:.1f} s "
             f"({1e3 * ref1['wall'] / ref1['steps']:.1f} ms per step).")
        emit()
    large = large_run(args.large_run)
    fits = {}
    for rule in rules:
        pr = [r for r in perc if r["rule"] == rule and r["percolated"]]
        if len(pr) >= 2:
            ns = [r["n"] for r in pr]
            fits[rule] = dict(steps=fit(ns, [r["steps"] for r in pr]), wall=fit(ns, [r["wall"] for r in pr]))
    import math
    est = {}
    for rule, fr in fits.items():
        ks, cs = fr["steps"]
        kw, cw = fr["wall"]
        s1024 = math.exp(cs) * 1024 ** ks
        w1024 = math.exp(cw) * 1024 ** kw
        est[rule] = dict(steps=s1024, wall_fit=w1024)
        emit(f"Fit ({rule}): steps ~ N^{ks:.2f}, wall ~ N^{kw:.2f}; extrapolated to N = 1024: "
             f"{s1024:.3g} steps, {w1024 / 3600:.3g} h from the wall-time fit.")
        step = (batched_step if rule == "batched" and batched_step and batched_step["n"] == 1024
                else split.get((1024, 2)) if rule == "event" else None)
        if step:
            w = s1024 * step["total"]
            est[rule]["wall_step"] = w
            emit(f"  From the measured N = 1024 {rule} step on 2 ranks ({step['total']:.2f} s/step, "
                 f"early steps) x {s1024:.3g} steps: {w / 3600:.3g} h.")
        emit()
    if fits:
        try:
            import matplotlib
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
            import numpy as np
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
            os.makedirs(os.path.join(ROOT, "docs", "figures"), exist_ok=True)
            fig.savefig(os.path.join(ROOT, "docs", "figures", "scaling.png"))
            emit("![steps and wall time to percolation against N](figures/scaling.png)")
            emit()
        except Exception as exc:  # noqa: BLE001 - the plot is optional
            emit(f"(plot failed: {exc})")

    # ---------------------------------------------------------------- targets
    emit("## Targets")
    emit()
    emit("| target | measured | reached |")
    emit("|---|---|---|")

    def target(name, value, ok):
        emit(f"| {name} | {value} | {'n/a (not measured)' if ok is None else ('yes' if ok else 'no')} |")
    nmax = max(solver) if solver else None
    s1024 = solver.get(1024)
    for kk in (1, 2):
        r = split.get((1024, kk))
        if r:
            target(f"pressure solve (assembly+ksp) at N=1024 < 0.5 s per step, {kk} rank(s)",
                   f"{r['ksp']:.2f} s ksp + {r['assembly']:.2f} s assembly", r["ksp"] + r["assembly"] < 0.5)
    target("pressure solve >= 10x faster than spsolve (N=1024, setup included)",
           f"{s1024['spsolve'] / s1024['petsc_setup_solve']:.1f}x (re-solve {s1024['spsolve'] / s1024['petsc_resolve']:.1f}x)"
           if s1024 else f"largest N measured: {nmax}",
           s1024['spsolve'] / s1024['petsc_setup_solve'] >= 10 if s1024 else None)
    r2 = split.get((1024, 2))
    target("coupled step at N=1024 < 1.5 s on 2 ranks", f"{r2['total']:.2f} s" if r2 else "-",
           r2["total"] < 1.5 if r2 else None)
    for n in sizes:
        if n >= 512 and (n, 1) in split and (n, 2) in split:
            s = split[(n, 1)]["total"] / split[(n, 2)]["total"]
            target(f"2 ranks >= 1.6x faster than 1 at N={n}", f"{s:.2f}x", s >= 1.6)
    if r2 or (1024, 1) in split:
        rr = r2 or split[(1024, 1)]
        target(f"<= 2 KB memory per pore at N=1024 (all ranks, {rr['ranks']} rank(s))",
               f"{rr['rss'] / 1024**2:.0f} B/pore",
               rr["rss"] / 1024**2 <= 2048)
    late = restart_memory(args.mid_run) if not args.quick else None
    if late:
        target(f"<= 2 KB memory per pore at N={late['n']} late in the real run (all ranks, {late['ranks']} "
               f"rank(s), {late['steps']} steps restarted from its step {late['step']}, the restart included)",
               f"{late['rss'] / late['n'] ** 2:.0f} B/pore", late["rss"] / late["n"] ** 2 <= 2048)
    ref = [r for r in perc if r["n"] == 50 and r["rule"] == "event"]
    target("reference case (50x50) to percolation < 20 s (2 ranks)",
           f"{ref[0]['wall']:.1f} s ({ref[0]['steps']} steps)" if ref else "-",
           ref[0]["wall"] < 20 if ref else None)
    target("reference case (50x50) to percolation < 3 s (1 rank)",
           f"{ref1['wall']:.1f} s ({ref1['steps']} steps, {1e3 * ref1['wall'] / ref1['steps']:.1f} ms per step)"
           if ref1 else "-", ref1["wall"] < 3 if ref1 else None)
    if large:
        target(f"coupled {large['n']}x{large['n']} to percolation < 30 min on 2 ranks (measured whole run, "
               f"{large['parts']} parts: docs/large-domain.md)",
               f"{large['wall'] / 60:.0f} min ({large['steps']} steps{'' if large['percolated'] else ', not yet percolated'})",
               large["wall"] < 1800 if large["percolated"] else None)
    for rule in ("batched", "event"):
        e = est.get(rule)
        if e:
            # Only steps x the measured N = 1024 step counts: the wall-time fit of small lattices is
            # dominated by per-step Python overhead and extrapolates far too low.
            w = e.get("wall_step")
            target(f"coupled 1024x1024 to percolation < 2 h on 2 ranks ({rule} step; estimate, not run)",
                   f"~{w / 3600:.2g} h ({e['steps']:.3g} steps x measured step cost)" if w
                   else f"wall-time fit only: ~{e['wall_fit'] / 3600:.2g} h", w < 7200 if w else None)
    mid = large_run(args.mid_run)
    if mid:
        name = (f"coupled {mid['n']}x{mid['n']} to percolation < 2 h on 2 ranks (the real run, "
                f"{os.path.relpath(args.mid_run, ROOT)})")
        if mid["percolated"]:
            target(name, f"{mid['wall'] / 3600:.2g} h ({mid['steps']} steps, whole run)", mid["wall"] < 7200)
        else:
            m = middle_window(mid, large) if large and large["percolated"] else None
            if m and m["reached"]:
                a, b = m["window"]
                target(name, f"~{m['whole_run'] / 3600:.2g} h: steps {a}-{b}, around the middle of the "
                             f"~{m['total']:.3g} steps projected from the N = {large['n']} run, "
                             f"{m['per_step']:.2f} s per step (own wall time); the run is at step {mid['steps']}",
                       m["whole_run"] < 7200)
            else:
                where = (f"; its middle, steps {m['window'][0]}-{m['window'][1]} of ~{m['total']:.3g} projected "
                         f"from the N = {large['n']} run, not reached yet") if m else ""
                target(name, f"in progress at step {mid['steps']}, S = {mid['saturation']:.3f} (own wall time "
                             f"{mid['wall'] / 3600:.1f} h){where}", None)
    small = large_run(args.small_run) if large and large["percolated"] else None
    if small and small["percolated"]:
        # The method's own check: the same estimate for the large run, which did finish.
        m = middle_window(large, small)
        if m and m["reached"]:
            a, b = m["window"]
            cost = m["per_step"] / (large["wall"] / large["steps"])
            emit()
            emit(f"The estimate from the middle, checked on the N = {large['n']} run, which finished: its total "
                 f"projected from the N = {small['n']} run, {m['total']:.0f} steps (it took {large['steps']}: "
                 f"x {m['total'] / large['steps']:.2f}), its steps {a}-{b} at {m['per_step']:.2f} s per step "
                 f"(its average {large['wall'] / large['steps']:.2f} s: x {cost:.2f}), {m['whole_run'] / 3600:.2f} h "
                 f"against the {large['wall'] / 3600:.2f} h it took (x {m['whole_run'] / large['wall']:.2f}).")
    emit()
    load1 = os.getloadavg()
    emit(f"Total wall time of this benchmark: {time.perf_counter() - t_start:.0f} s; load average at "
         f"the end {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f}.")
    emit()
    emit("Notes written by hand on these figures (what made the step faster, where the targets stand, "
         "how far this machine's timings spread): [performance-notes.md](performance-notes.md).")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
