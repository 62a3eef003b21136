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

from .core.errors import EXIT_INPUT, EXIT_OK, EXIT_WRITE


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
    "sweep": ({"--output", "--walltime"}, {"--help", "-h"}),
    "info": (set(), {"--help", "-h"}),
    "plot": ({"--group", "--magnify", "--out"}, {"--help", "-h"}),
    "export": ({"--format", "--step", "--out"}, {"--deformed", "--overwrite", "--help", "-h"}),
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
            if "-" + word in valued or ("-" + word in flags and word != "-help"):     # -help is PETSc's
                raise ArgumentError(f"{word} is not an option; hmpnm's own options have two dashes: -{word}")
            petsc.append(word)
            if k + 1 < len(words) and not _is_option(words[k + 1]):
                if words[k + 1].endswith(".toml") and not word.startswith("-options_file"):
                    raise ArgumentError(f"{words[k + 1]} follows the PETSc option {word} and would be its value; "
                                        f"put the CONFIG file before the PETSc options")
                petsc.append(words[k + 1])
                k += 1
        k += 1
    return own, petsc


class ArgumentError(ValueError):
    """A command line that would send one of hmpnm's arguments to PETSc (exit code 2)."""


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
    w = sub.add_parser("sweep", help="run a study of many cases in one mpirun (docs/running.md, Sweeps)",
                       add_help=False,
                       epilog="Under mpirun -n P the ranks form P / ranks_per_case groups; each takes the "
                              "next case.  Calling the same command again continues the sweep.  Options "
                              "with one dash go to PETSc, for every case.")
    w.add_argument("-h", "--help", action="help", help="show this help and exit")
    w.add_argument("sweep_file", help="sweep file (TOML: base, ranks_per_case, seeds, zip, [set], [vary])")
    w.add_argument("--output", required=True, metavar="DIR",
                   help="sweep directory: cases/<case>/ (one run each), summary.csv, sweep.toml")
    w.add_argument("--walltime", metavar="HH:MM:SS", default="",
                   help="checkpoint every running case and exit with code 4 before this wall-clock time")
    i = sub.add_parser("info", help="print the summary table of a run or a sweep (no MPI/PETSc needed)",
                       add_help=False)
    i.add_argument("-h", "--help", action="help", help="show this help and exit")
    i.add_argument("directory", help="run directory (holding run.h5), the run.h5 file, or a sweep directory")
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
    e = sub.add_parser("export", help="write a run's snapshots as VTK unstructured grids (.vtu, with a "
                       "run.pvd time collection) for meshio, ParaView, VisIt (no MPI/PETSc needed)",
                       add_help=False)
    e.add_argument("-h", "--help", action="help", help="show this help and exit")
    e.add_argument("directory", help="run directory (holding run.h5) or the run.h5 file")
    e.add_argument("--format", dest="fmt", default="vtu", choices=["vtu"], help="file format (default vtu)")
    e.add_argument("--step", default=None, metavar="K|final|initial",
                   help="export one snapshot (default: every snapshot)")
    e.add_argument("--deformed", action="store_true",
                   help="points at the deformed grain positions (default: the lattice at rest)")
    e.add_argument("--out", default=None, metavar="DIR", help="folder for the files (default: DIR/export)")
    e.add_argument("--overwrite", action="store_true", help="replace files exported before")
    return p


def _magnification(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value >= 0.0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


SERIAL_COMMANDS = ("info", "plot", "export")      # read run.h5 with h5py only; never initialise PETSc or MPI


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    if argv and argv[0] in OWN_OPTIONS:
        try:
            own, petsc_args = split_arguments(argv[0], argv[1:])
        except ArgumentError as exc:
            parser.error(str(exc))
        args = parser.parse_args([argv[0]] + own)
    else:
        args, petsc_args = parser.parse_args(argv), []     # no command: argparse says so
    if args.command in SERIAL_COMMANDS:
        if petsc_args:
            parser.error(f"unrecognized arguments: {' '.join(petsc_args)}")
        return {"info": _info, "plot": _plot, "export": _export}[args.command](args)
    # Signals first, and the guard process before MPI starts (jobs/guard.py): a rank stuck inside
    # MPI still ends on a second SIGTERM, and the watchdog ends a stalled job.
    from .jobs import guard
    from .jobs.signals import Signals
    Signals.install()
    guard.start()
    import petsc4py
    # PETSc's signal handler would abort on SIGTERM before the job can checkpoint (jobs/signals.py).
    petsc4py.init([sys.argv[0]] + petsc_args + ["-no_signal_handler"])
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    _abort_on_uncaught(comm)
    if args.command == "run":
        return _leave_after_write_failure(_run(args, comm), comm)
    if args.command == "sweep":
        from petsc4py import PETSc
        if PETSc.Options().hasName("help"):
            if comm.Get_rank() == 0:
                print("hmpnm sweep: -help: the solver options of a case are listed by "
                      "'hmpnm run CASE.toml -help'; nothing was run", flush=True)
            return EXIT_OK
        from .jobs import sweep
        return _leave_after_write_failure(sweep.run(args.sweep_file, args.output, args.walltime, comm), comm)
    return EXIT_INPUT  # pragma: no cover


def _leave_after_write_failure(code: int, comm) -> int:
    """After a failed write (exit code 5, agreed by every rank) HDF5's state may be broken: its own
    clean-up at exit would try to write the failed file again and crash (a segmentation fault in
    H5F__close_cb on one rank).  So the process ends here, after MPI, without HDF5's exit handlers."""
    if code != EXIT_WRITE:
        return code
    from mpi4py import MPI
    sys.stdout.flush()
    sys.stderr.flush()
    comm.Barrier()
    MPI.Finalize()
    os._exit(code)


def _abort_on_uncaught(comm) -> None:
    """An exception that reaches the top on one rank only would leave the others waiting in a
    collective call for ever: print it, then abort the whole job (exit code 1 from mpirun)."""
    if comm.Get_size() == 1:
        return
    previous = sys.excepthook

    def hook(kind, value, tb):
        previous(kind, value, tb)
        sys.stderr.flush()
        comm.Abort(1)
    sys.excepthook = hook


def _request(args):
    from .jobs.job import Request
    return Request(config=args.config, overrides=list(args.overrides), output=args.output,
                   restart=args.restart, walltime=args.walltime, overwrite=args.overwrite)


def _run(args, comm) -> int:
    from petsc4py import PETSc
    from .jobs import job
    if PETSc.Options().hasName("help"):
        return _help(args, comm)
    return job.run(_request(args), comm)


def _help(args, comm) -> int:
    """``-help``: PETSc has printed its general options; build the solvers of the configuration so
    that they list theirs (prefixes flow_ and mech_), then stop without running or writing."""
    from petsc4py import PETSc
    from .jobs import job
    from .core.config import Config
    from .core.errors import ConfigError, InputError
    from .solvers.flow import PressureSolver
    from .grid.lattice import Lattice
    from .solvers.mechanics import MechanicsSolver
    console = job.Console(comm)
    try:
        if args.config is None and args.restart is None:
            cfg = Config.load(None, args.overrides)
        else:
            plan, err, _ = job.prepare(_request(args), comm, claim_directory=False)
            if err is not None:
                console.error(err)
                return EXIT_INPUT
            cfg = plan.cfg
        if not cfg.mechanics.enabled:             # list the mech_ options all the same
            try:
                cfg = cfg.replace(mechanics__enabled=True)
            except ConfigError:
                cfg = cfg.replace(mechanics__enabled=True, mechanics__confining_stress=1e3)
        lat = Lattice(cfg, PETSc.COMM_WORLD)
        PressureSolver(lat, cfg)
        MechanicsSolver(lat, cfg)
    except InputError as exc:
        console.error(str(exc))
        return EXIT_INPUT
    console.say("hmpnm: -help: the options of the pressure solver (prefix flow_, a KSP) and of the "
                "grain mechanics (prefix mech_, a SNES) are listed above; nothing was run.  "
                "hmpnm's own options: hmpnm run --help")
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
    from .io.runfile import RunFileError, format_summary, summary
    try:
        if os.path.isfile(os.path.join(args.directory, "summary.csv")) and \
                os.path.isfile(os.path.join(args.directory, "sweep.toml")):
            from .jobs.sweep_store import format_sweep
            table = format_sweep(args.directory)
        else:
            table = format_summary(summary(args.directory))
    except RunFileError as exc:
        return _serial_fail(str(exc))
    try:
        print(table, flush=True)
    except BrokenPipeError:                     # `hmpnm info DIR | head`: the reader left, fine
        sys.stderr.close()
    return EXIT_OK


def _export(args) -> int:
    if _launcher_rank() != 0:
        return EXIT_OK
    from .io.export import export_run
    from .io.runfile import RunFileError
    try:
        paths = export_run(args.directory, out=args.out, step=args.step, deformed=args.deformed,
                           overwrite=args.overwrite, fmt=args.fmt)
    except RunFileError as exc:
        return _serial_fail(str(exc))
    except OSError as exc:                      # e.g. --out not writable, a full disk
        return _serial_fail(f"cannot write the export: {exc}")
    print(f"hmpnm: exported {len(paths)} file(s) to {os.path.dirname(paths[0])}: "
          f"{', '.join(os.path.basename(p) for p in paths)}", flush=True)
    return EXIT_OK


def _plot(args) -> int:
    if _launcher_rank() != 0:
        return EXIT_OK
    import matplotlib
    matplotlib.use("Agg")
    from .io.plots import plot_run
    from .io.runfile import RunFileError
    try:
        paths, used = plot_run(args.directory, group=args.group, magnify=args.magnify, out=args.out)
    except RunFileError as exc:
        return _serial_fail(str(exc))
    except OSError as exc:                      # e.g. --out not writable
        return _serial_fail(f"cannot write figures: {exc}")
    how = f" (displacement x {used['magnify']:g})" if used["magnify"] is not None else " (mid-planes)"
    print(f"hmpnm: figures of {used['group']}{how}: {', '.join(paths)}", flush=True)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
