"""The controller of a run (PyClaw's Controller): steps a :class:`~hmpnm_petsc.solvers.simulation.Simulation`
to its end and owns everything around the solver step.

Per step, in this order: the solver step; the series row (kept here, appended to run.h5 through
the writer); the deformation warnings; giving freed heap back (heap.py); a snapshot every
``output.every`` steps; the progress line; then the batch-job decisions, taken by all ranks
together: stop on a signal (signals.py) or before the wall-time limit, after a checkpoint, and
the periodic checkpoints.  Their flags are read near the step's end and reduced with its series
row, in the step's last reduction (``Simulation.at_row``).  None of this changes what the solver
computes: a run's numbers depend only on its configuration, its ranks and its PETSc options.

The same object runs a job (``hmpnm run``, a sweep's case), a script or a benchmark: without a
writer and a checkpoint directory it only steps, records and prints.
"""
from __future__ import annotations

import os
import time

from petsc4py import PETSc

from ..core.config import parse_walltime
from ..io.checkpoint import write_checkpoint
from ..io.series import SERIES, empty_series
from . import guard, heap
from .signals import Signals


_ASKED, _LATE, _SIGNAL = 1, 2, 3      # reasons to stop a run early, in rising precedence


class Controller:
    """Runs ``sim`` until it is finished or stopped.

    ``writer``: the run.h5 writer (io/writer.py) or None.  ``directory``: the run directory, whose
    ``checkpoints/`` receives the checkpoints (None: no checkpoints, signals not handled).
    ``walltime`` ("HH:MM:SS", default ``run.walltime``) counts from ``start`` (``time.perf_counter``;
    default now; a sweep passes its own start).  ``tick()`` is called once per step, near its end
    (a sweep's progress line); when it returns True on any rank, the run stops at that step as for a signal,
    after a checkpoint (a sweep whose disk filled: :attr:`tick_reason` says why).  ``say(text)``
    prints (default: rank 0 of the lattice's communicator).
    ``series`` and ``wall_offset`` [s] continue a restarted run's history and clock.
    """

    def __init__(self, sim, writer=None, directory: str | None = None, walltime: str = "",
                 start: float | None = None, tick=None, say=None, series: dict | None = None,
                 wall_offset: float = 0.0):
        self.sim, self.writer, self.cfg = sim, writer, sim.cfg
        self.say = say or (lambda text: PETSc.Sys.Print(text, comm=sim.lat.comm))
        self.series = empty_series(series)
        now = time.perf_counter()
        self._t0 = now - wall_offset
        # The series row's wall time and the batch-job flags, read by the step where it reduces the
        # row (Simulation.at_row), so that they need no reduction of their own.
        sim.at_row = self._at_row
        # The front the progress line measures from: the inlet block's, or a restarted run's last.
        radius = self.series["front_radius"][-1] if self.series["front_radius"] else sim.front_radius()
        self._last_print = (now, sim.state.step, radius)
        self.checkpoint_dir = os.path.join(directory, "checkpoints") if directory is not None else None
        self.limit = parse_walltime(walltime or self.cfg.run.walltime)
        self.start = now if start is None else start
        self._case_start = self._last_ckpt = now
        self._steps = 0
        self.tick = tick
        self.tick_reason = getattr(tick, "reason", "request")
        self.stop_reason = ""           #: "signal" or "wall-time limit" once stopped early
        self.last_path = None           #: the newest checkpoint written
        if self.checkpoint_dir is not None:
            Signals.install()

    # ------------------------------------------------------------ the loop
    def run(self, steps: int | None = None) -> bool:
        """Step until finished (or, with ``steps``, for at most that many steps); True when the run
        finished, False when it was stopped (signal, wall time, after a checkpoint) or took its
        ``steps``."""
        every = self.cfg.output.every
        sim = self.sim
        taken = 0
        while not sim.finished():
            if steps is not None and taken >= steps:
                return False
            taken += 1
            guard.beat("step", sim.state.step + 1)
            sim.step()
            self.record()
            heap.after_step(sim.state.step)
            if self.writer is not None and every and sim.state.step % every == 0:
                guard.beat("output", sim.state.step)
                self.writer.snapshot(f"step_{sim.state.step}", sim)
            self.progress()
            if self._stop_or_checkpoint():
                self.progress(force=True)
                return False
        self.progress(force=True)
        return True

    def record(self) -> dict:
        """The series row of the step just taken: kept, written, and its warnings said."""
        row = self.sim.measures(wall_time=time.perf_counter() - self._t0)
        for text in self.sim.deformation_warnings(row):
            self.say(text)
        for key in SERIES:
            self.series[key].append(row[key])
        if self.writer is not None:
            self.writer.append_series(row)
        return row

    def wall_time(self) -> float:
        """Seconds since the run started (restarts included), agreed by all ranks."""
        return self.sim.lat.max(time.perf_counter() - self._t0)

    # ------------------------------------------------------------ checkpoints, signals, wall time
    def checkpoint(self) -> str:
        """Write a checkpoint of the run as it stands (collective); returns its path."""
        guard.beat("checkpoint", self.sim.state.step)
        self.last_path = write_checkpoint(self.sim, self.series, self.wall_time(), self.checkpoint_dir,
                                          self.cfg.checkpoint.keep)
        self._last_ckpt = time.perf_counter()
        return self.last_path

    def _at_row(self) -> list:
        """This rank's values for the reduction of the step's series row (once per step, near its
        end): its wall time [s] since the run started, then the batch-job flags of
        :meth:`_stop_or_checkpoint`.  The tick is called here."""
        now = time.perf_counter()
        asked = bool(self.tick()) if self.tick is not None else False
        if self.checkpoint_dir is None:
            return [now - self._t0]
        self._steps += 1
        elapsed = now - self.start
        # elapsed + 2 x mean step time would cross the limit: stop while there is time to write.
        mean_step = (now - self._case_start) / self._steps
        late = self.limit > 0 and elapsed + 2.0 * mean_step > self.limit
        every = self.cfg.checkpoint.every_seconds
        # The three reasons to stop in their order of precedence (a signal, the wall time, the
        # tick's request): the largest code over ranks is the same on every rank.  Then whether a
        # timed checkpoint is due on some rank.
        code = _SIGNAL if Signals.name is not None else _LATE if late else _ASKED if asked else 0
        return [now - self._t0, code, float(every > 0 and now - self._last_ckpt >= every)]

    def _stop_or_checkpoint(self) -> bool:
        """After a step: True to stop the run (a checkpoint written); periodic checkpoints.  The
        decision is taken by all ranks alike, on the flags reduced with the step's series row."""
        if self.checkpoint_dir is None:
            return False
        kept = self.sim.row_extras
        if kept is None or kept[0] != self.sim.state.step:
            # The row was not reduced with them (a step without its row): reduce them here.
            _, reduced = self.sim.lat.combined(maxima=self._at_row())
            kept = (self.sim.state.step, list(reduced))
        why, seconds_due = kept[1][1], kept[1][2]
        c = self.cfg.checkpoint
        if why:
            self.stop_reason = {_SIGNAL: "signal", _LATE: "wall-time limit", _ASKED: self.tick_reason}[int(why)]
            self.checkpoint()
            return True
        due = (c.every_steps and self.sim.state.step % c.every_steps == 0) or seconds_due
        if due and not self.sim.finished():
            self.checkpoint()
        return False

    # ------------------------------------------------------------ progress
    def progress(self, force: bool = False) -> None:
        """Rank 0's progress line, every ``output.progress_seconds``."""
        period = self.cfg.output.progress_seconds
        if period <= 0 or not self.series["step"]:
            return
        now = time.perf_counter()
        t_last, step_last, r_last = self._last_print
        if not force and now - t_last < period:
            return
        st, lat = self.sim.state, self.sim.lat
        radius = self.series["front_radius"][-1]
        rate = (st.step - step_last) / max(now - t_last, 1e-12)
        r_perc = (lat.n - 1) * lat.a
        speed = (radius - r_last) / max(now - t_last, 1e-12)
        # An ETA only from a front that has moved by a pore spacing since the last line: from less,
        # the extrapolation is noise (it read 7.8e14 s at step 3 of a run), and none once percolated.
        eta = "        -"
        if not st.percolated and speed > 0 and radius - r_last >= lat.l:
            eta = f"{(r_perc - radius) / speed:7.0f} s"
        self.say(f"step {st.step:7d}  t {st.time:10.4e} s  P_in {st.p_in:10.4e} Pa  "
                 f"S {self.series['saturation'][-1]:6.4f}  front {radius / lat.a:6.1f} a  "
                 f"{rate:7.1f} steps/s  ETA {eta}" + ("  percolated" if st.percolated else ""))
        self._last_print = (now, st.step, radius)
