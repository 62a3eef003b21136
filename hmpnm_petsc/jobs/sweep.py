"""``hmpnm sweep SWEEP.toml --output DIR``: a study of many cases in one ``mpirun`` (the file
format: sweep_file.py; the directory: sweep_store.py).

Each group of k ranks takes the next case that is neither finished nor failed nor held by another
group (largest lattice first; the claim is an ``fcntl`` lock on ``DIR/.claims/<case>``, so groups
need no coordinator and a killed group's cases are free again), and runs it with job.py exactly as
``hmpnm run`` would on k ranks, in ``DIR/cases/<case>/``: the same run.h5, checkpoints and XDMF, the
same numbers bit for bit.  A case's messages go to its ``run.log``; its outcome to ``status.json``
(finished, failed with the message, or stopped); ``DIR/summary.csv`` is rebuilt from the case
directories after every case.  Calling the same command again continues: finished and failed cases
are kept, stopped ones restart from their checkpoints, pending ones run.  SIGTERM, SIGUSR1 and
``--walltime`` make every group checkpoint its case; the sweep then exits with 4.  A case that
cannot write its output (a full disk, exit code 5) is recorded as failed with its message, and every
group stops (they share the disk) at its next step, after a checkpoint where there is room; called
again, the sweep takes such a case up again.  Exit codes: 0 all finished, 3 some case failed, 4
stopped before the end, 5 a case could not write, 2 bad input.
"""
from __future__ import annotations

import os
import socket
import time

from ..core.config import parse_walltime
from ..core.errors import InputError
from .sweep_file import Case, Sweep, SweepError, load
from .sweep_store import (Claim, case_dir, case_state, has_checkpoint, read_status, write_failed, write_status,
                          write_summary)

STOP_MARK = ".write_failed"     #: in DIR: a case could not write; every group stops (they share the disk)


def _prepare(path: str, out: str, walltime: str, world_size: int) -> Sweep:
    """World rank 0: the sweep, checked against the directory (a second call must be the same sweep)."""
    if walltime:
        parse_walltime(walltime)
    sweep = load(path)
    if world_size % sweep.ranks_per_case:
        raise SweepError(f"{world_size} ranks cannot be split into groups of ranks_per_case = "
                         f"{sweep.ranks_per_case}: start the sweep on a multiple of {sweep.ranks_per_case} ranks")
    kept = os.path.join(out, "sweep.toml")
    if os.path.exists(kept):
        with open(kept) as fh:
            if fh.read() != sweep.text:
                raise SweepError(f"{out} holds another sweep ({kept} differs from {path}); choose another "
                                 f"--output or remove {out}")
    else:
        os.makedirs(out, exist_ok=True)
        with open(kept + ".tmp", "w") as fh:
            fh.write(sweep.text)
        os.replace(kept + ".tmp", kept)
    if os.path.exists(os.path.join(out, STOP_MARK)):
        os.rmdir(os.path.join(out, STOP_MARK))         # the last call's full disk: freed, we assume
    probe = Claim(out, Case(-1, ".probe", (), 0, sweep.bases[0]))
    try:
        probe.take()                      # groups claim cases by file locks: they must work here
    except OSError as exc:
        raise SweepError(f"{out}: the file system has no working file locks ({exc.strerror}); the groups of "
                         f"a sweep claim their cases with them: put the sweep directory elsewhere") from None
    probe.release()
    return sweep


def run(path: str, out: str, walltime: str, comm) -> int:
    """The whole sweep on ``comm`` (mpi4py COMM_WORLD); returns the exit code."""
    from . import job
    from .signals import Signals
    start = time.perf_counter()
    console = job.Console(comm)
    msg = None
    if comm.Get_rank() == 0:
        try:
            msg = ("ok", _prepare(path, out, walltime, comm.Get_size()))
        except (InputError, OSError) as exc:
            msg = ("error", str(exc))
        except Exception as exc:                # whatever it is, every rank must hear of it
            msg = ("error", f"{type(exc).__name__}: {exc}")
    status, payload = comm.bcast(msg, root=0)
    if status != "ok":
        console.error(payload)
        return job.EXIT_INPUT
    sweep = payload
    k = sweep.ranks_per_case
    group = comm.Split(comm.Get_rank() // k, comm.Get_rank())
    ngroups = comm.Get_size() // k
    limit = parse_walltime(walltime)
    Signals.install()
    order = sorted(sweep.cases, key=lambda c: (-c.n, c.index))
    progress = _Progress(comm, out, sweep, ngroups, start)
    progress.say(force=True)
    tick = _Tick(progress, out)
    while True:
        # The group's rank 0 picks the next case; the group follows.
        pick, claim = None, None
        if group.Get_rank() == 0:
            # No new case in the last 5 % of the time: it would only set up, checkpoint and stop.
            late = limit > 0 and time.perf_counter() - start > 0.95 * limit
            if Signals.name is None and not late and not tick.asked():
                for case in order:
                    if _done(out, case):
                        continue
                    claim = Claim(out, case)
                    if claim.take():
                        if _done(out, case):                      # finished meanwhile
                            claim.release()
                            continue
                        pick = case.index
                        break
                    claim = None
        pick = group.bcast(pick, root=0)
        if pick is None:
            break
        case = sweep.cases[pick]
        directory = case_dir(out, case)
        if group.Get_rank() == 0:
            os.makedirs(directory, exist_ok=True)
            write_status(out, case, {"status": "running", "host": socket.gethostname(), "pid": os.getpid()})
        restartable = group.bcast(has_checkpoint(out, case) and case_state(out, case) in ("stopped", "failed")
                                  if group.Get_rank() == 0 else None, root=0)
        req = job.Request(config=None if restartable else case.base,
                          overrides=[] if restartable else sweep.overrides(case), output=directory,
                          restart=directory if restartable else None, walltime=walltime,
                          overwrite=not restartable)     # a pending case's partial output is the sweep's own
        log = job.Console(group, log=os.path.join(directory, "run.log"))
        code = job.run(req, group, console=log, start=start, tick=tick)
        if group.Get_rank() == 0:
            outcome = {job.EXIT_OK: "finished", job.EXIT_STOPPED: "stopped"}.get(code, "failed")
            write_status(out, case, {"status": outcome, "exit": code, "message": log.last_error or ""})
            if code == job.EXIT_WRITE:
                tick.stop_all()
            claim.release()
            if not write_summary(out, sweep):
                print(f"hmpnm: warning: {out}/summary.csv could not be written; it holds the last one", flush=True)
        if code in (job.EXIT_STOPPED, job.EXIT_WRITE):
            break
    group.Free()
    comm.Barrier()
    code = job.EXIT_OK
    if comm.Get_rank() == 0:
        write_summary(out, sweep)
        states = [case_state(out, c) for c in sweep.cases]
        if any(write_failed(out, c) for c in sweep.cases):
            code = job.EXIT_WRITE
        elif any(s in ("stopped", "pending") for s in states):
            code = job.EXIT_STOPPED
        elif "failed" in states:
            code = job.EXIT_SOLVER
    code = comm.bcast(code, root=0)
    progress.say(force=True)
    if code == job.EXIT_WRITE:
        console.say(f"hmpnm: sweep stopped: a case could not write its output (its message is in its run.log "
                    f"and status.json); free some space, then continue with the same command "
                    f"(hmpnm sweep {path} --output {out})")
    elif code == job.EXIT_STOPPED:
        console.say(f"hmpnm: sweep stopped before its end; continue it with the same command "
                    f"(hmpnm sweep {path} --output {out})")
    elif code == job.EXIT_SOLVER:
        console.say(f"hmpnm: sweep ended; some cases failed (their messages are in {out}/summary.csv "
                    f"and their run.log)")
    return code


def _done(out: str, case: Case) -> bool:
    """Finished, or failed for a reason of its own (a write failure is not: the case runs again)."""
    return case_state(out, case) in ("finished", "failed") and not write_failed(out, case)


class _Tick:
    """What a case's controller calls after every step: the sweep's progress line, and whether the
    sweep must stop because some case could not write (DIR/.write_failed; looked for at most once
    a second)."""
    reason = "the sweep's stop: another case could not write its output"

    def __init__(self, progress, out: str):
        self.progress, self.mark = progress, os.path.join(out, STOP_MARK)
        self._seen, self._last = False, 0.0

    def __call__(self) -> bool:
        self.progress.say()
        return self.asked()

    def asked(self) -> bool:
        now = time.perf_counter()
        if not self._seen and now - self._last >= 1.0:
            self._last = now
            self._seen = os.path.exists(self.mark)
        return self._seen

    def stop_all(self) -> None:
        self._seen = True
        try:
            os.mkdir(self.mark)            # a directory: it needs no data block on a full disk
        except OSError:
            pass


class _Progress:
    """World rank 0's progress line (cases done / total, running, ETA), every 10 s at step ends."""

    def __init__(self, comm, out, sweep, ngroups, start):
        self.rank = comm.Get_rank()
        self.out, self.sweep, self.ngroups, self.start = out, sweep, ngroups, start
        self.last = 0.0

    def say(self, force: bool = False) -> None:
        if self.rank != 0:
            return
        now = time.perf_counter()
        if not force and now - self.last < 10.0:
            return
        self.last = now
        states = [read_status(self.out, c).get("status", "pending") for c in self.sweep.cases]
        done = sum(s in ("finished", "failed") for s in states)
        running = sum(s == "running" for s in states)
        total = len(states)
        elapsed = now - self.start
        eta = "-"
        if 0 < done < total:
            eta = f"{elapsed / done * (total - done):.0f} s"
        print(f"sweep: {done}/{total} cases done ({sum(s == 'failed' for s in states)} failed), "
              f"{running} running, {elapsed:.0f} s elapsed, ETA {eta}", flush=True)
