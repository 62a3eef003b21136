"""Command line: ``hmpnm run CONFIG [--set section.key=value ...] [--output DIR] [PETSc options]``.

Exit codes: 0 finished, 2 bad input (configuration, files, checkpoints), 3 a solver failed (the output
written so far is flushed and closed first), 4 checkpointed and stopped before the end (signal or
wall-time limit; continue with ``--restart DIR``).  Errors are printed once, by rank 0, as one line.
"""
from __future__ import annotations

import argparse
import os
import sys

EXIT_OK, EXIT_INPUT, EXIT_SOLVER, EXIT_STOPPED = 0, 2, 3, 4


def _parser():
    p = argparse.ArgumentParser(prog="hmpnm", description=__doc__.split("\n")[0],
                                epilog="Unrecognised options starting with '-' are passed to PETSc "
                                       "(e.g. -flow_ksp_monitor, -log_view).")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run one configuration")
    r.add_argument("config", nargs="?", help="TOML run file (see runs/); optional with --restart")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one configuration key (repeatable)")
    r.add_argument("--output", "-o", default=None, help="output directory (default: output, or the "
                   "restarted run's directory)")
    r.add_argument("--restart", metavar="DIR|FILE", help="continue from the newest valid checkpoint of a "
                   "run directory, or from one checkpoint file")
    r.add_argument("--walltime", metavar="HH:MM:SS", default="",
                   help="checkpoint and exit with code 4 before this wall-clock time")
    i = sub.add_parser("info", help="print the summary of a finished run")
    i.add_argument("directory")
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args, petsc_args = _parser().parse_known_args(argv)
    import petsc4py
    # PETSc's signal handler would abort on SIGTERM before the job can checkpoint (jobcontrol.py).
    petsc4py.init([sys.argv[0]] + petsc_args + ["-no_signal_handler"])
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    if args.command == "run":
        return _run(args, comm)
    if args.command == "info":
        return _info(args, comm)
    return EXIT_INPUT  # pragma: no cover


def _fail(comm, message: str, code: int) -> int:
    if comm.Get_rank() == 0:
        print(f"hmpnm: error: {message}", file=sys.stderr, flush=True)
    return code


def _resolve(args):
    """Rank 0: the configuration, checkpoint to restart from and output directory (or ConfigError)."""
    from .config import Config, ConfigError
    from .checkpoint import check_compatible, find_checkpoint, validate
    if args.walltime:
        from .config import parse_walltime
        parse_walltime(args.walltime)
    if args.restart is None:
        if args.config is None:
            raise ConfigError("hmpnm run needs a CONFIG file (or --restart DIR)")
        return Config.load(args.config, args.overrides), None, args.output or "output", []
    ckpt, notes = find_checkpoint(args.restart)
    ckpt_cfg = Config.load_text(validate(ckpt)["config"])
    if args.config is not None:
        cfg = Config.load(args.config, args.overrides)
    else:
        cfg = Config.load_text(ckpt_cfg.to_toml(), args.overrides)
    check_compatible(ckpt_cfg, cfg, ckpt)
    out = args.output
    if out is None:
        out = args.restart if os.path.isdir(args.restart) else os.path.dirname(os.path.dirname(os.path.abspath(ckpt)))
    return cfg, ckpt, out, notes


def _load_config(args, comm):
    """Rank 0 reads and validates; the others receive the result, so every rank agrees on success
    or failure and nobody hangs."""
    from .config import Config, ConfigError
    if comm.Get_rank() == 0:
        try:
            cfg, ckpt, out, notes = _resolve(args)
            msg = ("ok", (cfg.to_toml(), ckpt, out, notes))
        except ConfigError as exc:
            msg = ("error", str(exc))
    else:
        msg = None
    status, payload = comm.bcast(msg, root=0)
    if status != "ok":
        return None, payload
    text, ckpt, out, notes = payload
    return (Config.from_toml(text), ckpt, out, notes), None


def _run(args, comm) -> int:
    resolved, err = _load_config(args, comm)
    if err is not None:
        return _fail(comm, err, EXIT_INPUT)
    cfg, ckpt, outdir, notes = resolved
    from petsc4py import PETSc
    from .checkpoint import load_state
    from .errors import SolverError
    from .jobcontrol import JobControl
    from .lattice import Lattice
    from .output import Writer
    from .simulation import Simulation, State

    for note in notes:
        PETSc.Sys.Print(f"hmpnm: {note}")
    lat = Lattice(cfg, PETSc.COMM_WORLD)
    if ckpt is None:
        writer = Writer(outdir, cfg, lat)
        sim = Simulation(cfg, lat, writer)
        writer.initial(sim)
    else:
        state = State.initial(lat)
        restored = load_state(ckpt, lat, state)
        probe = Simulation(cfg, lat, None, state=state, series=restored["series"])
        if probe.finished():
            PETSc.Sys.Print(f"hmpnm: {ckpt} is the end of a finished run (step {state.step}, "
                            f"{'percolated' if state.percolated else 'stopped'}); nothing to do")
            return EXIT_OK
        writer = Writer(outdir, cfg, lat, resume_step=state.step)
        writer.restore_series(restored["series"])
        sim = Simulation(cfg, lat, writer, state=state, series=restored["series"],
                         wall_offset=restored["wall_time"])
        sim.flow.x.getArray()[:] = lat.pores(state.p).ravel()     # the warm start the run had
        sim.flow.x.assemble()
        PETSc.Sys.Print(f"hmpnm: restarted from {ckpt} at step {state.step}, t = {state.time:.6g} s")
    PETSc.Sys.Print(f"hmpnm: {cfg.lattice.n} x {cfg.lattice.n} pores on {comm.Get_size()} rank(s), "
                    f"M = {cfg.fluids.mu_in / cfg.fluids.mu_def:g}, Ca = {cfg.capillary_number:.3e}, "
                    f"mechanics {'on' if cfg.mechanics.enabled else 'off'}; output {writer.path}")
    jobs = JobControl(cfg, outdir, args.walltime).install()
    try:
        finished = sim.run(after_step=jobs)
    except SolverError as exc:
        writer.close()          # series and snapshots so far; no half-finished step as "final"
        return _fail(comm, str(exc), EXIT_SOLVER)
    if not finished:
        writer.close(sim)
        PETSc.Sys.Print(f"hmpnm: stopped by {jobs.stop_reason} at step {sim.state.step}; checkpoint "
                        f"{jobs.last_path}; continue with: hmpnm run --restart {outdir}")
        return EXIT_STOPPED
    if cfg.checkpoint.at_end:
        jobs.checkpoint(sim)
    writer.close(sim)
    st, ser = sim.state, sim.series
    PETSc.Sys.Print(
        f"hmpnm: {st.step} steps, {'percolated' if st.percolated else 'stopped'} at t = {st.time:.6g} s, "
        f"final P_in = {st.p_in:.6g} Pa, saturation = {ser['saturation'][-1]:.4f}, "
        f"wall time {ser['wall_time'][-1]:.2f} s")
    PETSc.Sys.Print(
        f"hmpnm: solver totals: flow KSP {sum(ser['flow_iterations'])} iterations in "
        f"{sum(ser['active_set_iterations'])} solves; mechanics SNES {sum(ser['mech_iterations'])} Newton / "
        f"{sum(ser['mech_ksp_iterations'])} KSP iterations; max open contacts {max(ser['n_open_contacts'], default=0)}")
    return EXIT_OK


def _info(args, comm) -> int:
    import os
    import h5py
    path = os.path.join(args.directory, "run.h5") if os.path.isdir(args.directory) else args.directory
    if not os.path.isfile(path):
        return _fail(comm, f"no run file at {path}", EXIT_INPUT)
    if comm.Get_rank() == 0:
        with h5py.File(path, "r") as h5:
            s = h5["series"]
            n = len(s["step"])
            rows = [("steps", n), ("percolated", bool(h5.attrs["percolated"])), ("ranks", int(h5.attrs["n_ranks"]))]
            if n:
                rows += [("final time [s]", f"{s['time'][-1]:.6g}"),
                         ("saturation at end", f"{s['saturation'][-1]:.4f}"),
                         ("final P_in [Pa]", f"{s['p_in'][-1]:.6g}"),
                         ("max P_in [Pa]", f"{s['p_in'][:].max():.6g}"),
                         ("wall time [s]", f"{s['wall_time'][-1]:.2f}")]
            for k, v in rows:
                print(f"{k:24s} {v}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
