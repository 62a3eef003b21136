"""Command line: ``hmpnm run CONFIG [--set section.key=value ...] [--output DIR] [PETSc options]``.

Exit codes: 0 finished, 2 bad input (configuration, files), 3 a solver failed (the output written so
far is flushed and closed first).  Errors are printed once, by rank 0, as one line.
"""
from __future__ import annotations

import argparse
import sys

EXIT_OK, EXIT_INPUT, EXIT_SOLVER = 0, 2, 3


def _parser():
    p = argparse.ArgumentParser(prog="hmpnm", description=__doc__.split("\n")[0],
                                epilog="Unrecognised options starting with '-' are passed to PETSc "
                                       "(e.g. -flow_ksp_monitor, -log_view).")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run one configuration")
    r.add_argument("config", help="TOML run file (see runs/)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one configuration key (repeatable)")
    r.add_argument("--output", "-o", default="output", help="output directory (default: output)")
    i = sub.add_parser("info", help="print the summary of a finished run")
    i.add_argument("directory")
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args, petsc_args = _parser().parse_known_args(argv)
    import petsc4py
    petsc4py.init([sys.argv[0]] + petsc_args)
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


def _load_config(args, comm):
    """Rank 0 reads and validates; the others receive the resolved text, so every rank agrees on
    success or failure and nobody hangs."""
    from .config import Config, ConfigError
    if comm.Get_rank() == 0:
        try:
            cfg = Config.load(args.config, args.overrides)
            msg = ("ok", cfg.to_toml())
        except ConfigError as exc:
            msg = ("error", str(exc))
    else:
        msg = None
    status, text = comm.bcast(msg, root=0)
    if status != "ok":
        return None, text
    return Config.from_toml(text), None


def _run(args, comm) -> int:
    cfg, err = _load_config(args, comm)
    if err is not None:
        return _fail(comm, err, EXIT_INPUT)
    from petsc4py import PETSc
    from .errors import SolverError
    from .lattice import Lattice
    from .output import Writer
    from .simulation import Simulation

    lat = Lattice(cfg, PETSc.COMM_WORLD)
    writer = Writer(args.output, cfg, lat)
    sim = Simulation(cfg, lat, writer)
    writer.initial(sim)
    PETSc.Sys.Print(f"hmpnm: {cfg.lattice.n} x {cfg.lattice.n} pores on {comm.Get_size()} rank(s), "
                    f"M = {cfg.fluids.mu_in / cfg.fluids.mu_def:g}, Ca = {cfg.capillary_number:.3e}, "
                    f"mechanics {'on' if cfg.mechanics.enabled else 'off'}; output {writer.path}")
    try:
        sim.run()
    except SolverError as exc:
        writer.close()          # series and snapshots so far; no half-finished step as "final"
        return _fail(comm, str(exc), EXIT_SOLVER)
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
