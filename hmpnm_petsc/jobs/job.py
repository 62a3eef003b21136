"""One run as a batch job, on any communicator: from what the user asked (a configuration or a
checkpoint to restart from, an output directory) to an exit code.

``hmpnm run`` runs one job on COMM_WORLD; ``hmpnm sweep`` runs many, each on a sub-communicator of
its own, and gets from each exactly what ``hmpnm run`` on that many ranks would write.  Rank 0 of
the job's communicator reads and validates everything and claims the output directory
(rundir.py), then tells the others, so that every rank agrees on success or failure and nobody
hangs.  Messages go through a :class:`Console` (the terminal, or a case's log file in a sweep).

Exit codes: 0 finished, 2 bad input, 3 a solver failed (last good state checkpointed), 4 stopped
by a signal or the wall-time limit after a checkpoint.
"""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field

from ..core.errors import EXIT_INPUT, EXIT_OK, EXIT_SOLVER, EXIT_STOPPED, EXIT_WRITE, WriteError


class Console:
    """Where a job's messages go: printed by rank 0 of ``comm`` to the terminal, or appended to
    ``log`` (a path) when given.  Errors go to stderr (or the log)."""

    def __init__(self, comm, log: str | None = None):
        self.comm, self.log = comm, log
        self.rank = comm.Get_rank()
        self.last_error = None          #: the last error message (a sweep records it)
        self.last_exception = None      #: the exception behind it, when there was one (the Python API raises it)

    def _write(self, text: str, stream) -> None:
        if self.rank != 0:
            return
        if self.log is not None:
            try:
                with open(self.log, "a") as fh:
                    fh.write(text + "\n")
                return
            except OSError:                 # a full disk: the terminal then, so nothing is lost
                pass
        print(text, file=stream, flush=True)

    def say(self, text: str) -> None:
        self._write(text, sys.stdout)

    def error(self, text: str, exc: BaseException | None = None) -> None:
        self.last_error, self.last_exception = text, exc
        self._write(f"hmpnm: error: {text}", sys.stderr)


@dataclass
class Request:
    """What a job is asked to do (the options of ``hmpnm run``)."""
    config: str | None = None               #: TOML run file
    overrides: list = field(default_factory=list)   #: "section.key=value" strings
    output: str | None = None               #: output directory
    restart: str | None = None              #: run directory or checkpoint file to continue from
    walltime: str = ""                      #: "HH:MM:SS"
    overwrite: bool = False                 #: replace a run already in the output directory


@dataclass
class Plan:
    """A validated job: the configuration, the checkpoint to continue from (None for a new run),
    the output directory and notes for the user (e.g. a file moved aside)."""
    cfg: object
    ckpt: str | None
    outdir: str
    notes: list


def run_dir_of(ckpt: str) -> str:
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


def resolve(req: Request):
    """Rank 0: the configuration, the checkpoint's own configuration, the checkpoint, the output
    directory and notes; raises an InputError.  No file is touched here."""
    from ..io.checkpoint import check_compatible, find_checkpoint, validate
    from ..core.config import Config, ConfigError, parse_walltime
    from ..solvers.pressure_ksp import resolve_pc
    if req.walltime:
        parse_walltime(req.walltime)
    if req.restart is None:
        if req.config is None:
            raise ConfigError("hmpnm run needs a CONFIG file (or --restart DIR)")
        cfg, ckpt_cfg, ckpt, out, notes = Config.load(req.config, req.overrides), None, None, req.output or "output", []
    else:
        ckpt, notes = find_checkpoint(req.restart)
        ckpt_cfg = Config.load_text(validate(ckpt)["config"])
        if req.config is not None:
            cfg = Config.load(req.config, req.overrides)
        else:
            cfg = Config.load_text(ckpt_cfg.to_toml(), req.overrides)
        check_compatible(ckpt_cfg, cfg, ckpt)
        out = req.output or run_dir_of(ckpt)
    resolve_pc(cfg.solver.flow_pc)          # a PC this PETSc lacks: an input error before any file is made
    return cfg, ckpt_cfg, ckpt, out, notes


def take_lock(out: str, notes: list):
    """Rank 0: the output directory's lock (rundir.py), held until the job ends."""
    from ..core.errors import OutputError
    from .rundir import RunLock
    try:
        lock = RunLock(out).acquire()
    except OSError as exc:
        raise OutputError(f"cannot create output directory {out}: {exc.strerror or exc}") from None
    if lock.previous:
        notes.append(f"took over the lock of {out} from a job that ended without releasing it "
                     f"({lock.previous})")
    return lock


def claim(req: Request, ckpt_cfg, ckpt, out: str, notes: list, lock=None):
    """Rank 0: lock the output directory (unless ``lock`` is held already), refuse to replace a
    run unless ``overwrite``, and on a restart check run.h5 (moved aside and rebuilt from the
    checkpoint if a kill damaged it).  Returns the lock, held until the job ends."""
    from ..io.run_check import check_run_file
    from .rundir import RunDirectoryError, clear_run, move_aside, run_contents
    lock = lock or take_lock(out, notes)
    try:
        continuing = ckpt is not None and _same_place(out, run_dir_of(ckpt))
        if not continuing:
            present = run_contents(out)
            if present and not req.overwrite:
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


def prepare(req: Request, comm, claim_directory: bool = True):
    """Collective: rank 0 resolves (and claims the directory), the others receive the outcome.
    Returns (plan, error message, lock); the lock is rank 0's, None elsewhere."""
    from ..core.config import Config
    from ..core.errors import InputError
    lock = None
    if comm.Get_rank() == 0:
        try:
            if req.restart is not None and claim_directory:
                # Lock first, then choose the checkpoint: no other job can write a newer one meanwhile.
                out = req.output or (req.restart if os.path.isdir(req.restart) else run_dir_of(req.restart))
                early = []
                lock = take_lock(out, early) if os.path.isdir(out) else None
                try:
                    cfg, ckpt_cfg, ckpt, out, notes = resolve(req)
                    notes = early + notes
                    lock = claim(req, ckpt_cfg, ckpt, out, notes, lock)
                except BaseException:
                    if lock is not None:
                        lock.release()
                    lock = None
                    raise
            else:
                cfg, ckpt_cfg, ckpt, out, notes = resolve(req)      # validated before any file is made
                if claim_directory:
                    lock = claim(req, ckpt_cfg, ckpt, out, notes)
            msg = ("ok", (cfg.to_toml(), ckpt, out, notes))
        except (InputError, OSError) as exc:
            msg = ("error", str(exc))
        except Exception as exc:          # unreadable file, bad checkpoint attributes, ...: never hang
            msg = ("error", f"{type(exc).__name__}: {exc}")
    else:
        msg = None
    status, payload = comm.bcast(msg, root=0)
    if status != "ok":
        return None, payload, None
    text, ckpt, out, notes = payload
    return Plan(Config.from_toml(text), ckpt, out, notes), None, lock


def run(req: Request, comm, console: Console | None = None, start: float | None = None, tick=None) -> int:
    """The whole job on ``comm`` (an mpi4py communicator): prepare, simulate, release the
    directory.  ``start`` is the time (``time.perf_counter``) the wall-time limit counts from;
    ``tick()`` is called after every step (a sweep's progress line)."""
    from petsc4py import PETSc
    from ..core.errors import InputError
    from ..grid.lattice import Lattice
    console = console or Console(comm)
    plan, err, lock = prepare(req, comm)
    if err is not None:
        console.error(err)
        return EXIT_INPUT
    try:
        for note in plan.notes:
            console.say(f"hmpnm: {note}")
        lat = Lattice(plan.cfg, PETSc.Comm(comm))
        try:
            code = simulate(plan, lat, req.walltime, console, start, tick)
        except InputError as exc:     # the same on all ranks
            console.error(str(exc), exc)
            code = EXIT_INPUT
        except WriteError as exc:     # while setting up: run.h5 or the first checkpoint (all ranks)
            console.error(f"{exc}; {_kept(plan.outdir)}", exc)
            code = EXIT_WRITE
        lat.destroy()
    except BaseException:
        if lock is not None:                    # a bug: the job ends; no barrier that could hang
            lock.release()
        raise
    comm.Barrier()                              # nobody writes any more: the directory is free
    if lock is not None:
        lock.release()
    return code


def _completeness(run_h5: str, step: int) -> str:
    """"missing", "incomplete" (no final fields or fewer series rows than ``step``) or "complete"."""
    import h5py
    if not os.path.isfile(run_h5):
        return "missing"
    with h5py.File(run_h5, "r", locking=False) as h5:
        rows = len(h5["series/step"]) if "series/step" in h5 else 0
        return "complete" if "fields/final" in h5 and rows == step else "incomplete"


def _peak_memory(comm) -> int:
    """Peak resident memory [bytes] of this process, summed over the ranks (Linux: ru_maxrss in KiB)."""
    import resource
    return int(comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024))


def simulate(plan: Plan, lat, walltime: str, console: Console, start: float | None = None, tick=None) -> int:
    """Run (or continue) the simulation of ``plan`` on ``lat``; returns the exit code."""
    from . import guard
    from .signals import Signals
    Signals.install()                 # before the set-up: a SIGTERM during it stops at step 1
    guard.limits(plan.cfg.run.watchdog_seconds, plan.cfg.run.watchdog_factor)
    guard.beat("setup", 0)
    try:
        return _simulate(plan, lat, walltime, console, start, tick)
    finally:
        guard.beat("idle", 0)         # between jobs (a sweep's next claim, its last barrier): unwatched


def _simulate(plan: Plan, lat, walltime: str, console: Console, start: float | None = None, tick=None) -> int:
    controller = None
    try:
        if plan.ckpt is None:
            controller = _fresh(plan, lat, walltime, console, start, tick)
        else:
            controller = _restarted(plan, lat, walltime, console, start, tick)
    except BaseException:
        # Set-up failed (an output error, a signal): free the solvers before the caller frees the
        # lattice they live on; the step loop's own errors are handled in _run_to_end.
        if controller is not None:
            controller.sim.destroy()
        raise
    if isinstance(controller, int):               # the checkpoint was the end of a finished run
        return controller
    try:
        return _run_to_end(plan, controller, console)
    finally:
        controller.sim.destroy()


def _controller(plan: Plan, sim, writer, walltime, console, start, tick, restored=None):
    from .controller import Controller
    return Controller(sim, writer, plan.outdir, walltime, start=start, tick=tick, say=console.say,
                      series=restored["series"] if restored else None,
                      wall_offset=restored["wall_time"] if restored else 0.0)


def _fresh(plan: Plan, lat, walltime, console, start, tick):
    """A new run: solvers, run.h5 with the initial fields, and a checkpoint of step 0."""
    from ..io.writer import Writer
    from ..solvers.simulation import Simulation
    # The solvers first: a PETSc option they refuse (-flow_pc_type nosuchpc) then ends the job
    # before run.h5 exists, so the corrected command can be run again as it is.
    sim = Simulation(plan.cfg, lat)
    try:
        writer = Writer(plan.outdir, plan.cfg, lat)
        writer.initial(sim)
        controller = _controller(plan, sim, writer, walltime, console, start, tick)
        controller.checkpoint()                  # step 0: a run killed at once can still be restarted
    except BaseException:
        sim.destroy()
        raise
    return controller


def _restarted(plan: Plan, lat, walltime, console, start, tick):
    """A run continued from its checkpoint: the state, the series and the solver's memory restored,
    run.h5 cut back to the checkpoint's step (or rebuilt), later checkpoints set aside.  Returns
    the exit code instead when the checkpoint is the end of a finished run."""
    from ..io.checkpoint import load_state, restore_flow_memory, restore_mech_memory, set_aside_after
    from ..io.writer import Writer
    from ..solvers.simulation import Simulation, State
    cfg, ckpt, outdir, say = plan.cfg, plan.ckpt, plan.outdir, console.say
    state = State.initial(lat)
    restored = load_state(ckpt, lat, state)
    # One Simulation, built before its writer: a second one (a probe for finished()) cost
    # ~120 MiB per rank at N = 1024 that its destroy() did not give back to the system.
    sim = Simulation(cfg, lat, state=state)
    try:
        sim.restore_flags(restored["flags"])
        if sim.finished():
            _complete_finished(plan, sim, restored, console)
            sim.destroy()
            return EXIT_OK
        writer = Writer(outdir, cfg, lat, resume_step=state.step)
        writer.restore_series(restored["series"])
        if writer.created:
            writer.initial(sim)               # a new or rebuilt run.h5: the drawn apertures too
        # Checkpoints after this one belong to the abandoned continuation: never restart from them.
        moved = set_aside_after(os.path.join(outdir, "checkpoints"), state.step, lat.mpi)
        if moved:
            say(f"hmpnm: moved {len(moved)} later checkpoint(s) of the abandoned continuation "
                f"to {os.path.join(outdir, 'checkpoints', 'abandoned')}")
        sim.flow.x.getArray()[:] = lat.pores(state.p).ravel()     # the warm start the run had
        sim.flow.x.assemble()
        restore_flow_memory(sim.flow, lat, restored["flow_memory"])
        restore_mech_memory(sim.mechanics, lat, restored["mech_memory"])
        controller = _controller(plan, sim, writer, walltime, console, start, tick, restored)
    except BaseException:
        sim.destroy()
        raise
    say(f"hmpnm: restarted from {ckpt} at step {state.step}, t = {state.time:.6g} s")
    return controller


def _complete_finished(plan: Plan, sim, restored: dict, console: Console) -> None:
    """A restart from the last checkpoint of a finished run: nothing to compute; run.h5 is
    completed (or rebuilt) from the checkpoint if it lacks its end."""
    from ..io.writer import Writer
    state, ckpt, outdir, comm = sim.state, plan.ckpt, plan.outdir, sim.lat.mpi
    console.say(f"hmpnm: {ckpt} is the end of a finished run (step {state.step}, "
                f"{'percolated' if state.percolated else 'stopped'}); nothing to do")
    run_h5 = os.path.join(outdir, "run.h5")
    state_of_file = comm.bcast(_completeness(run_h5, state.step) if comm.Get_rank() == 0 else None, root=0)
    if state_of_file == "complete":
        return
    # Moved aside as damaged, deleted, or cut short between the last checkpoint and its end: the
    # checkpoint holds the series and the final state.
    writer = Writer(outdir, plan.cfg, sim.lat, resume_step=None if state_of_file == "missing" else state.step)
    writer.restore_series(restored["series"])
    if writer.created:
        writer.initial(sim)
    writer.close(sim)
    console.say(f"hmpnm: {'rebuilt' if writer.created else 'completed'} {run_h5} (series and final fields) "
                f"from {ckpt}")


def _run_to_end(plan: Plan, controller, console: Console) -> int:
    """The step loop and its four endings: finished (0), stopped by a signal or the wall time
    after a checkpoint (4), a solver failure with the last good state checkpointed (3), a write
    that failed (5)."""
    sim, writer, cfg, say = controller.sim, controller.writer, plan.cfg, console.say
    lat, comm = sim.lat, sim.lat.mpi
    grid = f" (process grid {' x '.join(map(str, lat.procs))})" if comm.Get_size() > 1 else ""
    say(f"hmpnm: {' x '.join([str(cfg.lattice.n)] * cfg.lattice.dim)} pores on {comm.Get_size()} rank(s){grid}, "
        f"M = {cfg.fluids.mu_in / cfg.fluids.mu_def:g}, Ca = {cfg.capillary_number:.3e}, "
        f"mechanics {'on' if cfg.mechanics.enabled else 'off'}, pressure PC {sim.flow.pc_type}; "
        f"output {writer.path}")
    try:
        return _run_and_close(plan, controller, console)
    except WriteError as exc:
        return _write_failed(plan, controller, console, exc)


def _kept(outdir: str) -> str:
    """What a user is told about the checkpoints after a failed write."""
    from ..io.checkpoint import newest_complete
    newest = newest_complete(os.path.join(outdir, "checkpoints"))
    if newest is None:
        return "no checkpoint was written; free some space, then run again with --overwrite"
    return f"the newest checkpoint, {newest}, is kept; free some space, then continue with: hmpnm run --restart {outdir}"


def _write_failed(plan: Plan, controller, console: Console, exc) -> int:
    """run.h5, run.xdmf or a checkpoint could not be written, and every rank knows it (io/h5.py):
    nothing more goes to run.h5, whose last batch may be missing; the state of the last completed
    step is checkpointed if the failure was not a checkpoint's own and there is room for one; one
    line; exit code 5."""
    sim = controller.sim
    note = ""
    if not (exc.path + os.sep).startswith(controller.checkpoint_dir + os.sep) and sim.state.step > 0:
        try:
            path = controller.checkpoint()
            note = f"; the state of step {sim.state.step} is checkpointed in {path}"
        except WriteError:
            pass
    console.error(f"{exc}{note}; {_kept(plan.outdir)}", exc)
    return EXIT_WRITE


def _run_and_close(plan: Plan, controller, console: Console) -> int:
    from ..core.errors import SolverError
    sim, writer, cfg, say = controller.sim, controller.writer, plan.cfg, console.say
    comm = sim.lat.mpi
    try:
        finished = controller.run()
    except SolverError as exc:
        sim.restore_step_start()              # the last good state: the end of the previous step
        saved = controller.checkpoint() if sim.state.step > 0 else None
        writer.close()          # series and snapshots so far; no half-finished step as "final"
        console.error(str(exc) + (f"; last good state (step {sim.state.step}) in {saved}" if saved else ""), exc)
        return EXIT_SOLVER
    if not finished:
        writer.close(sim, peak_memory=_peak_memory(comm))
        say(f"hmpnm: stopped by {controller.stop_reason} at step {sim.state.step}; checkpoint "
            f"{controller.last_path}; continue with: hmpnm run --restart {plan.outdir}")
        return EXIT_STOPPED
    if cfg.checkpoint.at_end:
        controller.checkpoint()
    writer.close(sim, peak_memory=_peak_memory(comm))
    st, ser = sim.state, controller.series
    say(f"hmpnm: {st.step} steps, {'percolated' if st.percolated else 'stopped'} at t = {st.time:.6g} s, "
        f"final P_in = {st.p_in:.6g} Pa, saturation = {ser['saturation'][-1]:.4f}, "
        f"wall time {ser['wall_time'][-1]:.2f} s")
    say(f"hmpnm: solver totals: flow KSP {sum(ser['flow_iterations'])} iterations in "
        f"{sum(ser['active_set_iterations'])} solves ({sim.flow.pc_type}, {sim.flow.pc_setups} set-ups); "
        f"mechanics SNES {sum(ser['mech_iterations'])} Newton / "
        f"{sum(ser['mech_ksp_iterations'])} KSP iterations"
        + (f" ({sim.mechanics.pc_setups} preconditioner set-ups)" if sim.mechanics is not None and sim.mechanics.keeps_pc else "")
        + "; max open contacts "
        f"{max(ser['n_open_contacts'], default=0)}; peak memory {writer.peak_memory / 2**20:.0f} MiB (all ranks)")
    return EXIT_OK
