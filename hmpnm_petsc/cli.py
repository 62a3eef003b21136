"""Command line: ``hmpnm run CONFIG [--set section.key=value ...] [--output DIR] [PETSc options]``,
``hmpnm info DIR`` and ``hmpnm plot DIR [--group G] [--magnify M] [--out FOLDER]``.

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
    i = sub.add_parser("info", help="print the summary table of a run (no MPI/PETSc needed)")
    i.add_argument("directory", help="run directory (holding run.h5) or the run.h5 file")
    g = sub.add_parser("plot", help="write PNG figures of a run: saturation with the deformed lattice, "
                       "aperture change, P_in (no MPI/PETSc needed)")
    g.add_argument("directory", help="run directory (holding run.h5) or the run.h5 file")
    g.add_argument("--group", default=None, metavar="final|step_<k>",
                   help="field snapshot to draw (default: final, else the newest step_<k>)")
    g.add_argument("--magnify", type=_magnification, default=None, metavar="M",
                   help="displacement magnification of the drawn lattice (default: a round factor "
                        "that makes the largest displacement about 0.3 grain spacings)")
    g.add_argument("--out", default=None, metavar="DIR", help="folder for the PNGs (default: DIR/figures)")
    return p


def _magnification(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value >= 0.0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


SERIAL_COMMANDS = ("info", "plot")      # read run.h5 with h5py only; never initialise PETSc or MPI


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    args, petsc_args = parser.parse_known_args(argv)
    if args.command in SERIAL_COMMANDS:
        if petsc_args:
            parser.error(f"unrecognized arguments: {' '.join(petsc_args)}")
        return _info(args) if args.command == "info" else _plot(args)
    import petsc4py
    # PETSc's signal handler would abort on SIGTERM before the job can checkpoint (jobcontrol.py).
    petsc4py.init([sys.argv[0]] + petsc_args + ["-no_signal_handler"])
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    if args.command == "run":
        return _run(args, comm)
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
        except Exception as exc:          # unreadable file, bad checkpoint attributes, ...: never hang
            msg = ("error", f"{type(exc).__name__}: {exc}")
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
    from .config import ConfigError
    from .lattice import Lattice
    from .output import OutputError

    for note in notes:
        PETSc.Sys.Print(f"hmpnm: {note}")
    lat = Lattice(cfg, PETSc.COMM_WORLD)
    try:
        return _simulate(cfg, lat, ckpt, outdir, args, comm)
    except (OutputError, ConfigError) as exc:     # e.g. a flow_pc this PETSc lacks (same on all ranks)
        return _fail(comm, str(exc), EXIT_INPUT)


def _simulate(cfg, lat, ckpt, outdir, args, comm) -> int:
    from petsc4py import PETSc
    from .checkpoint import discard_after, load_state
    from .errors import SolverError
    from .jobcontrol import JobControl
    from .output import Writer
    from .simulation import Simulation, State
    from .flow import resolve_pc

    resolve_pc(cfg.solver.flow_pc)            # a PC this PETSc lacks: exit 2 before any output is written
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
        if writer.created:
            writer.initial(sim)               # a new output directory: the drawn apertures too
        # Checkpoints after this one belong to the abandoned continuation: never restart from them.
        discard_after(os.path.join(outdir, "checkpoints"), state.step, comm)
        sim.flow.x.getArray()[:] = lat.pores(state.p).ravel()     # the warm start the run had
        sim.flow.x.assemble()
        PETSc.Sys.Print(f"hmpnm: restarted from {ckpt} at step {state.step}, t = {state.time:.6g} s")
    PETSc.Sys.Print(f"hmpnm: {cfg.lattice.n} x {cfg.lattice.n} pores on {comm.Get_size()} rank(s), "
                    f"M = {cfg.fluids.mu_in / cfg.fluids.mu_def:g}, Ca = {cfg.capillary_number:.3e}, "
                    f"mechanics {'on' if cfg.mechanics.enabled else 'off'}, pressure PC {sim.flow.pc_type}; "
                    f"output {writer.path}")
    jobs = JobControl(cfg, outdir, args.walltime).install()
    try:
        finished = sim.run(after_step=jobs)
    except SolverError as exc:
        sim.restore_step_start()              # the last good state: the end of the previous step
        saved = jobs.checkpoint(sim) if sim.state.step > 0 else None
        writer.close()          # series and snapshots so far; no half-finished step as "final"
        return _fail(comm, str(exc) + (f"; last good state (step {sim.state.step}) in {saved}" if saved else ""),
                     EXIT_SOLVER)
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
        f"{sum(ser['active_set_iterations'])} solves ({sim.flow.pc_type}, {sim.flow.pc_setups} set-ups since the "
        f"last (re)start); mechanics SNES {sum(ser['mech_iterations'])} Newton / "
        f"{sum(ser['mech_ksp_iterations'])} KSP iterations; max open contacts {max(ser['n_open_contacts'], default=0)}")
    return EXIT_OK


def _launcher_rank() -> int:
    """This process's rank when started by mpirun/srun (from the launcher's environment), else 0.
    ``info`` and ``plot`` do not use MPI: under ``mpirun -n k`` only rank 0 does the work."""
    for var in ("OMPI_COMM_WORLD_RANK", "PMIX_RANK", "PMI_RANK", "SLURM_PROCID"):
        value = os.environ.get(var, "")
        if value.isdigit():
            return int(value)
    return 0


def _serial_fail(message: str) -> int:
    print(f"hmpnm: error: {message}", file=sys.stderr, flush=True)
    return EXIT_INPUT


def _info(args) -> int:
    if _launcher_rank() != 0:
        return EXIT_OK
    from .plotting import RunFileError, format_summary, summary
    try:
        table = format_summary(summary(args.directory))
    except RunFileError as exc:
        return _serial_fail(str(exc))
    print(table, flush=True)
    return EXIT_OK


def _plot(args) -> int:
    if _launcher_rank() != 0:
        return EXIT_OK
    import matplotlib
    matplotlib.use("Agg")
    from .plotting import RunFileError, plot_run
    try:
        paths, used = plot_run(args.directory, group=args.group, magnify=args.magnify, out=args.out)
    except RunFileError as exc:
        return _serial_fail(str(exc))
    except OSError as exc:                      # e.g. --out not writable
        return _serial_fail(f"cannot write figures: {exc}")
    print(f"hmpnm: figures of {used['group']} (displacement x {used['magnify']:g}): {', '.join(paths)}",
          flush=True)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
