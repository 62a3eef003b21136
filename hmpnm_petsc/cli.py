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


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors printed once (by launcher rank 0) and no abbreviations."""

    def __init__(self, *args, **kw):
        kw.setdefault("allow_abbrev", False)
        super().__init__(*args, **kw)

    def error(self, message):
        if _launcher_rank() == 0:
            self.print_usage(sys.stderr)
            print(f"{self.prog}: error: {message}", file=sys.stderr, flush=True)
        sys.exit(EXIT_INPUT)


#: hmpnm's own options per command: those that take a value, and flags.  Only these exact long
#: names are hmpnm's (``--name value`` or ``--name=value``); every other word starting with one dash
#: is PETSc's and reaches PETSc unchanged, with its value (see :func:`split_arguments`).
OWN_OPTIONS = {
    "run": ({"--set", "--output", "--restart", "--walltime"}, {"--overwrite", "--help", "-h"}),
    "info": (set(), {"--help", "-h"}),
    "plot": ({"--group", "--magnify", "--out"}, {"--help", "-h"}),
}


def _is_number(word: str) -> bool:
    try:
        float(word)
        return True
    except ValueError:
        return False


def _is_option(word: str) -> bool:
    return word.startswith("-") and len(word) > 1 and not _is_number(word)


def split_arguments(command: str, words: list[str]) -> tuple[list[str], list[str]]:
    """Split the words after the command into hmpnm's and PETSc's.

    hmpnm's are the exact long options of :data:`OWN_OPTIONS` (no abbreviation) and positional
    words.  Any other option goes to PETSc unchanged, followed by the next word when that word is
    not an option itself, which is how PETSc reads a command line (``-flow_ksp_rtol 1e-8``,
    ``-options_file f``, ``-log_view :log.txt``).  So a positional word (the CONFIG file) must not
    directly follow a PETSc option: put it first.  ``--`` options other than hmpnm's are left to
    argparse, which rejects them."""
    valued, flags = OWN_OPTIONS[command]
    own, petsc = [], []
    k = 0
    while k < len(words):
        word = words[k]
        name, eq, _ = word.partition("=")
        if name in valued:
            if not eq:
                if k + 1 >= len(words):
                    own.append(word)            # argparse reports the missing value
                    break
                word = f"{name}={words[k + 1]}"
                k += 1
            own.append(word)
        elif word in flags or word.startswith("--") or not _is_option(word):
            own.append(word)
        else:
            petsc.append(word)
            if k + 1 < len(words) and not _is_option(words[k + 1]):
                petsc.append(words[k + 1])
                k += 1
        k += 1
    return own, petsc


def _parser():
    p = _Parser(prog="hmpnm", description=__doc__.split("\n")[0], add_help=False,
                epilog="Options with one dash go to PETSc unchanged (e.g. -flow_ksp_monitor, -log_view, "
                       "-options_file FILE, -help); put CONFIG before them.")
    p.add_argument("-h", "--help", action="help", help="show this help and exit")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    r = sub.add_parser("run", help="run one configuration", add_help=False,
                       epilog="Every option with one dash goes to PETSc unchanged, with its value "
                              "(-flow_ksp_monitor, -mech_snes_monitor, -log_view, -options_left, "
                              "-options_file FILE); -help lists the flow_ and mech_ solver options "
                              "and exits without running.  Put CONFIG before PETSc options.")
    r.add_argument("-h", "--help", action="help", help="show this help and exit")
    r.add_argument("config", nargs="?", help="TOML run file (see runs/); optional with --restart")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one configuration key (repeatable)")
    r.add_argument("--output", default=None, help="output directory (default: output, or the "
                   "restarted run's directory); refused if it holds a run, unless --overwrite")
    r.add_argument("--overwrite", action="store_true",
                   help="replace the run in the output directory (its run.h5, run.xdmf, checkpoints)")
    r.add_argument("--restart", metavar="DIR|FILE", help="continue from the newest valid checkpoint of a "
                   "run directory, or from one checkpoint file")
    r.add_argument("--walltime", metavar="HH:MM:SS", default="",
                   help="checkpoint and exit with code 4 before this wall-clock time")
    i = sub.add_parser("info", help="print the summary table of a run (no MPI/PETSc needed)", add_help=False)
    i.add_argument("-h", "--help", action="help", help="show this help and exit")
    i.add_argument("directory", help="run directory (holding run.h5) or the run.h5 file")
    g = sub.add_parser("plot", help="write PNG figures of a run: saturation with the deformed lattice, "
                       "aperture change, P_in (no MPI/PETSc needed)", add_help=False)
    g.add_argument("-h", "--help", action="help", help="show this help and exit")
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
    if argv and argv[0] in OWN_OPTIONS:
        own, petsc_args = split_arguments(argv[0], argv[1:])
        args = parser.parse_args([argv[0]] + own)
    else:
        args, petsc_args = parser.parse_args(argv), []     # no command: argparse says so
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


def _run_dir_of(ckpt: str) -> str:
    """The run directory a checkpoint file belongs to (DIR for DIR/checkpoints/ckpt_*.h5)."""
    folder = os.path.dirname(os.path.abspath(ckpt))
    return os.path.dirname(folder) if os.path.basename(folder) == "checkpoints" else folder


def _same_place(a: str, b: str) -> bool:
    return os.path.realpath(a) == os.path.realpath(b)


def _snapshot_list(steps: list[int]) -> str:
    names = [f"step_{k}" for k in steps]
    if len(names) > 6:
        return f"{', '.join(names[:3])}, ..., {names[-1]} ({len(names)} snapshots)"
    return ", ".join(names)


def _resolve(args):
    """Rank 0: the configuration, checkpoint to restart from, output directory and notes (or a
    ConfigError).  No file is touched here."""
    from .config import Config, ConfigError
    from .checkpoint import check_compatible, find_checkpoint, validate
    if args.walltime:
        from .config import parse_walltime
        parse_walltime(args.walltime)
    if args.restart is None:
        if args.config is None:
            raise ConfigError("hmpnm run needs a CONFIG file (or --restart DIR)")
        return Config.load(args.config, args.overrides), None, None, args.output or "output", []
    ckpt, notes = find_checkpoint(args.restart)
    ckpt_cfg = Config.load_text(validate(ckpt)["config"])
    if args.config is not None:
        cfg = Config.load(args.config, args.overrides)
    else:
        cfg = Config.load_text(ckpt_cfg.to_toml(), args.overrides)
    check_compatible(ckpt_cfg, cfg, ckpt)
    return cfg, ckpt_cfg, ckpt, args.output or _run_dir_of(ckpt), notes


def _resolve_checked(args):
    """:func:`_resolve`, plus what must hold before any file is made: a preconditioner this PETSc has."""
    from .flow import resolve_pc
    resolved = _resolve(args)
    resolve_pc(resolved[0].solver.flow_pc)
    return resolved


def _claim(args, ckpt_cfg, ckpt, out, notes):
    """Rank 0: lock the output directory, refuse to replace a run unless --overwrite, and on a
    restart check run.h5 (moved aside and rebuilt from the checkpoint if a kill damaged it).
    Returns the lock, held until the process ends."""
    from .output import OutputError, check_run_file
    from .rundir import RunDirectoryError, RunLock, clear_run, move_aside, run_contents
    try:
        lock = RunLock(out).acquire()
    except OSError as exc:
        raise OutputError(f"cannot create output directory {out}: {exc.strerror or exc}") from None
    try:
        if lock.previous:
            notes.append(f"took over the lock of {out} from a job that ended without releasing it "
                         f"({lock.previous})")
        continuing = ckpt is not None and _same_place(out, _run_dir_of(ckpt))
        if not continuing:
            present = run_contents(out)
            if present and not args.overwrite:
                raise RunDirectoryError(
                    f"output directory {out} already holds a run ({', '.join(present)}); continue it "
                    f"with 'hmpnm run --restart {out}', or replace it with --overwrite")
            if present:
                clear_run(out)
                notes.append(f"--overwrite: removed the run that was in {out} ({', '.join(present)})")
            return lock
        run_h5 = os.path.join(out, "run.h5")
        reason = check_run_file(run_h5)
        if reason is not None:
            import h5py
            with h5py.File(ckpt, "r", locking=False) as h5:
                step = int(h5.attrs["step"])
            every = ckpt_cfg.output.every
            lost = [k for k in range(every, step + 1, every)] if every else []
            what = f"snapshots lost: {_snapshot_list(lost)}" if lost else "no snapshot was lost"
            if os.path.exists(run_h5):
                moved = move_aside(run_h5, "damaged")
                notes.append(f"{run_h5} cannot be continued ({reason}); moved aside to {moved} and "
                             f"rebuilt from {os.path.basename(ckpt)}: series complete, {what}")
            else:
                notes.append(f"{run_h5} is missing; rebuilt from {os.path.basename(ckpt)}: series "
                             f"complete, {what}")
        return lock
    except BaseException:
        lock.release()
        raise


def _load_config(args, comm, claim: bool = True):
    """Rank 0 reads and validates (and claims the output directory); the others receive the
    result, so every rank agrees on success or failure and nobody hangs.  Returns
    ((cfg, ckpt, out, notes), error, lock); the lock is rank 0's, None elsewhere."""
    from .config import Config, ConfigError
    lock = None
    if comm.Get_rank() == 0:
        try:
            cfg, ckpt_cfg, ckpt, out, notes = _resolve_checked(args)
            if claim:
                lock = _claim(args, ckpt_cfg, ckpt, out, notes)
            msg = ("ok", (cfg.to_toml(), ckpt, out, notes))
        except (ConfigError, OSError) as exc:       # OutputError is an OSError
            msg = ("error", str(exc))
        except Exception as exc:          # unreadable file, bad checkpoint attributes, ...: never hang
            msg = ("error", f"{type(exc).__name__}: {exc}")
    else:
        msg = None
    status, payload = comm.bcast(msg, root=0)
    if status != "ok":
        return None, payload, None
    text, ckpt, out, notes = payload
    return (Config.from_toml(text), ckpt, out, notes), None, lock


def _run(args, comm) -> int:
    from petsc4py import PETSc
    if PETSc.Options().hasName("help"):
        return _help(args, comm)
    resolved, err, lock = _load_config(args, comm)
    if err is not None:
        return _fail(comm, err, EXIT_INPUT)
    cfg, ckpt, outdir, notes = resolved
    from .config import ConfigError
    from .lattice import Lattice
    from .output import OutputError

    try:
        for note in notes:
            PETSc.Sys.Print(f"hmpnm: {note}")
        lat = Lattice(cfg, PETSc.COMM_WORLD)
        try:
            code = _simulate(cfg, lat, ckpt, outdir, args, comm)
        except (OutputError, ConfigError) as exc:     # e.g. a flow_pc this PETSc lacks (same on all ranks)
            code = _fail(comm, str(exc), EXIT_INPUT)
    except BaseException:
        if lock is not None:                    # a bug: the job ends; no barrier that could hang
            lock.release()
        raise
    comm.Barrier()                              # nobody writes any more: the directory is free
    if lock is not None:
        lock.release()
    return code


def _help(args, comm) -> int:
    """``-help``: PETSc has printed its general options; build the solvers of the configuration so
    that they list theirs (prefixes flow_ and mech_), then stop without running or writing."""
    from petsc4py import PETSc
    from .config import ConfigError
    from .flow import PressureSolver
    from .lattice import Lattice
    from .mechanics import MechanicsSolver
    if args.config is None and args.restart is None:
        from .config import Config
        try:
            cfg = Config.load(None, args.overrides)
        except ConfigError as exc:
            return _fail(comm, str(exc), EXIT_INPUT)
    else:
        resolved, err, _ = _load_config(args, comm, claim=False)
        if err is not None:
            return _fail(comm, err, EXIT_INPUT)
        cfg = resolved[0]
    if not cfg.mechanics.enabled:                 # list the mech_ options all the same
        try:
            cfg = cfg.replace(mechanics__enabled=True)
        except ConfigError:
            cfg = cfg.replace(mechanics__enabled=True, mechanics__confining_stress=1e3)
    lat = Lattice(cfg, PETSc.COMM_WORLD)
    try:
        PressureSolver(lat, cfg)
        MechanicsSolver(lat, cfg)
    except ConfigError as exc:
        return _fail(comm, str(exc), EXIT_INPUT)
    PETSc.Sys.Print("hmpnm: -help: the options of the pressure solver (prefix flow_, a KSP) and of the "
                    "grain mechanics (prefix mech_, a SNES) are listed above; nothing was run.  "
                    "hmpnm's own options: hmpnm run --help")
    return EXIT_OK


def _simulate(cfg, lat, ckpt, outdir, args, comm) -> int:
    from petsc4py import PETSc
    from .checkpoint import load_state, restore_flow_memory, set_aside_after
    from .errors import SolverError
    from .jobcontrol import JobControl
    from .output import Writer
    from .simulation import Simulation, State

    jobs = JobControl(cfg, outdir, args.walltime)
    if ckpt is None:
        writer = Writer(outdir, cfg, lat)
        sim = Simulation(cfg, lat, writer)
        writer.initial(sim)
        jobs.checkpoint(sim)                  # step 0: a run killed at once can still be restarted
    else:
        state = State.initial(lat)
        restored = load_state(ckpt, lat, state)
        probe = Simulation(cfg, lat, None, state=state, series=restored["series"])
        if probe.finished():
            PETSc.Sys.Print(f"hmpnm: {ckpt} is the end of a finished run (step {state.step}, "
                            f"{'percolated' if state.percolated else 'stopped'}); nothing to do")
            run_h5 = os.path.join(outdir, "run.h5")
            if not comm.bcast(os.path.isfile(run_h5) if comm.Get_rank() == 0 else None, root=0):
                # Moved aside as damaged (or deleted): the checkpoint holds the series and the final state.
                writer = Writer(outdir, cfg, lat)
                writer.restore_series(restored["series"])
                probe.writer = writer
                writer.initial(probe)
                writer.close(probe)
                PETSc.Sys.Print(f"hmpnm: rebuilt {run_h5} (series and final fields) from {ckpt}")
            return EXIT_OK
        writer = Writer(outdir, cfg, lat, resume_step=state.step)
        writer.restore_series(restored["series"])
        sim = Simulation(cfg, lat, writer, state=state, series=restored["series"],
                         wall_offset=restored["wall_time"])
        if writer.created:
            writer.initial(sim)               # a new or rebuilt run.h5: the drawn apertures too
        # Checkpoints after this one belong to the abandoned continuation: never restart from them.
        moved = set_aside_after(os.path.join(outdir, "checkpoints"), state.step, comm)
        if moved:
            PETSc.Sys.Print(f"hmpnm: moved {len(moved)} later checkpoint(s) of the abandoned continuation "
                            f"to {os.path.join(outdir, 'checkpoints', 'abandoned')}")
        sim.flow.x.getArray()[:] = lat.pores(state.p).ravel()     # the warm start the run had
        sim.flow.x.assemble()
        restore_flow_memory(sim.flow, lat, restored["flow_memory"])
        PETSc.Sys.Print(f"hmpnm: restarted from {ckpt} at step {state.step}, t = {state.time:.6g} s")
    PETSc.Sys.Print(f"hmpnm: {cfg.lattice.n} x {cfg.lattice.n} pores on {comm.Get_size()} rank(s), "
                    f"M = {cfg.fluids.mu_in / cfg.fluids.mu_def:g}, Ca = {cfg.capillary_number:.3e}, "
                    f"mechanics {'on' if cfg.mechanics.enabled else 'off'}, pressure PC {sim.flow.pc_type}; "
                    f"output {writer.path}")
    jobs.install()
    try:
        finished = sim.run(after_step=jobs)
    except SolverError as exc:
        sim.restore_step_start()              # the last good state: the end of the previous step
        saved = jobs.checkpoint(sim) if sim.state.step > 0 else None
        writer.close()          # series and snapshots so far; no half-finished step as "final"
        return _fail(comm, str(exc) + (f"; last good state (step {sim.state.step}) in {saved}" if saved else ""),
                     EXIT_SOLVER)
    if not finished:
        writer.close(sim, peak_memory=_peak_memory(comm))
        PETSc.Sys.Print(f"hmpnm: stopped by {jobs.stop_reason} at step {sim.state.step}; checkpoint "
                        f"{jobs.last_path}; continue with: hmpnm run --restart {outdir}")
        return EXIT_STOPPED
    if cfg.checkpoint.at_end:
        jobs.checkpoint(sim)
    writer.close(sim, peak_memory=_peak_memory(comm))
    st, ser = sim.state, sim.series
    PETSc.Sys.Print(
        f"hmpnm: {st.step} steps, {'percolated' if st.percolated else 'stopped'} at t = {st.time:.6g} s, "
        f"final P_in = {st.p_in:.6g} Pa, saturation = {ser['saturation'][-1]:.4f}, "
        f"wall time {ser['wall_time'][-1]:.2f} s")
    PETSc.Sys.Print(
        f"hmpnm: solver totals: flow KSP {sum(ser['flow_iterations'])} iterations in "
        f"{sum(ser['active_set_iterations'])} solves ({sim.flow.pc_type}, {sim.flow.pc_setups} set-ups); "
        f"mechanics SNES {sum(ser['mech_iterations'])} Newton / "
        f"{sum(ser['mech_ksp_iterations'])} KSP iterations; max open contacts {max(ser['n_open_contacts'], default=0)}; "
        f"peak memory {writer.peak_memory / 2**20:.0f} MiB (all ranks)")
    return EXIT_OK


def _peak_memory(comm) -> int:
    """Peak resident memory [bytes] of this process, summed over the ranks (Linux: ru_maxrss in KiB)."""
    import resource
    return int(comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024))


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
    try:
        print(table, flush=True)
    except BrokenPipeError:                     # `hmpnm info DIR | head`: the reader left, fine
        sys.stderr.close()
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
