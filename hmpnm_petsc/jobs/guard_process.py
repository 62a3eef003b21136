"""The guard of one rank: a small process that ends the rank when the rank itself cannot
(docs/running.md, "A job that cannot go on").  Started by guard.py as a plain script
(``python -S -E guard_process.py ...``), so it imports nothing of the package, nor MPI.

A rank stuck inside MPI, HDF5 or a PETSc solve runs no Python: its signal handlers wait for the
call to return, which a collective that another rank left never does.  What still runs is the C
part of Python's signal handling, which writes each signal's number into the rank's wakeup pipe,
and this process reads it:

- a second SIGTERM or SIGINT (the first asks the job to checkpoint and stop, which the rank does at
  its next step boundary): the rank has GRACE seconds to leave by itself (its handler exits at once
  when it runs); then this process kills it.  mpirun then ends the other ranks.
- the watchdog: the rank reports its progress on a second pipe, one line per phase (``step K``,
  ``output K``, ``checkpoint K``, ...).  When a phase lasts longer than ``factor`` times the
  longest one of its kind so far and at least ``seconds``, the rank is stalled: this process says
  which phase of which step, and kills it.

A job suspended as a whole (SIGSTOP, SIGTSTP, a scheduler's suspend) stops its guards too; the
time they did not run is not counted.  Either way the rank dies by SIGKILL (exit status 137 from the shell; mpirun reports the signal),
and the newest checkpoint on disk, written before, is kept.  The pipes' end (the rank exited)
ends this process; SIGTERM, SIGINT and SIGUSR1 do not (they are the rank's to handle).

Usage: guard_process.py SIGNAL_FD PROGRESS_FD RANK PARENT_PID
"""
import os
import select
import signal
import sys
import time

GRACE = 3.0                         #: seconds a rank has to leave by itself after a second signal
TICK = 1.0                          #: the guard looks at least this often [s]
SUSPENDED = 4.0                     #: a pause of its own longer than this is a suspended job, not a stall [s]
SIGNALS_TO_END = (signal.SIGTERM, signal.SIGINT)


def say(text: str) -> None:
    os.write(2, f"hmpnm: {text}\n".encode())


def kill(parent: int) -> None:
    try:
        os.kill(parent, signal.SIGKILL)
    except OSError:
        pass


def main(signal_fd: int, progress_fd: int, rank: int, parent: int) -> None:
    # The job's signals reach this process through the rank's wakeup pipe.  Sent to the whole
    # process group (Ctrl-C at a terminal, mpirun ending a job), they must not end it first: the
    # rank's next signal would find the pipe broken, and Python prints a traceback for that.
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1):
        signal.signal(sig, signal.SIG_IGN)
    seconds, factor = 0.0, 0.0          # the watchdog is off until the rank sends its limits
    longest: dict[str, float] = {}
    phase, step, since = "setup", 0, time.monotonic()
    ends = 0
    pending = b""
    last = time.monotonic()
    while True:
        limit = None
        if seconds > 0 and phase != "idle":
            limit = max(seconds, factor * longest.get(phase, 0.0))
        wait = TICK if limit is None else min(TICK, max(0.0, since + limit - time.monotonic()))
        ready, _, _ = select.select([signal_fd, progress_fd], [], [], wait)
        now = time.monotonic()
        if now - last > TICK + SUSPENDED:
            # This process was not running (the job suspended as a whole: SIGSTOP, a scheduler's
            # suspend): that time is nobody's stall.
            since += now - last - TICK
        last = now
        if os.getppid() != parent:
            return
        if signal_fd in ready:
            data = os.read(signal_fd, 64)
            if not data:
                return
            ends += sum(1 for b in data if b in SIGNALS_TO_END)
            if ends >= 2:
                if rank == 0:
                    say("a second SIGTERM/SIGINT: the job ends now; the newest checkpoint is kept")
                deadline = now + GRACE
                while time.monotonic() < deadline and os.getppid() == parent:
                    time.sleep(0.05)
                kill(parent)
                return
        if progress_fd in ready:
            data = os.read(progress_fd, 4096)
            if not data:
                return
            pending += data
            *lines, pending = pending.split(b"\n")
            for line in lines:
                words = line.decode().split()
                if len(words) == 3 and words[0] == "limits":
                    seconds, factor = float(words[1]), float(words[2])
                elif len(words) == 2:
                    longest[phase] = max(longest.get(phase, 0.0), now - since)
                    phase, step, since = words[0], int(words[1]), now
            continue
        if limit is not None and now - since >= limit:
            say(f"watchdog (rank {rank}): no progress for {now - since:.0f} s in phase '{phase}' of step {step} "
                      f"(the limit: {factor:g} x the longest so far, at least {seconds:g} s; run.watchdog_seconds, "
                      f"run.watchdog_factor); the job ends now; the newest checkpoint is kept")
            kill(parent)
            return


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:5]))
