"""When the disk fills, or the file system turns read-only, or a rank hangs: a clean end on any rank
count, and a restart that continues the run (docs/running.md, "When the disk fills").

The disks are small tmpfs mounts (CI runs as root); where mounting is refused the tests are
skipped with the reason.  The stalled rank is tests/mpi/stall_case.py."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import ENV, MPIRUN, ROOT, assert_same_series, read_run, run_cli

REF = os.path.join(ROOT, "runs", "reference.toml")
SHORT = ["--set", "run.max_steps=300", "--set", "output.progress_seconds=0"]
pytestmark = pytest.mark.mpi


class Disk:
    """A tmpfs of a given size at PATH, resizable, unmounted at the end."""

    def __init__(self, path, size: str):
        self.path = str(path)
        os.makedirs(self.path, exist_ok=True)
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", self.path],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({(proc.stderr or proc.stdout).strip()}): "
                        "the disk-full tests need root")

    def remount(self, options: str) -> None:
        subprocess.run(["mount", "-o", f"remount,{options}", self.path], check=True)

    def umount(self) -> None:
        subprocess.run(["umount", "-l", self.path], check=False)


@pytest.fixture
def disk(tmp_path):
    made = []

    def make(size: str, name: str = "fs") -> Disk:
        d = Disk(tmp_path / name, size)
        made.append(d)
        return d
    yield make
    for d in made:
        d.umount()


def _cmd(args, np_):
    cmd = [sys.executable, "-m", "hmpnm_petsc.cli", *args]
    return (MPIRUN + ["-n", str(np_)] + cmd) if np_ > 1 else cmd


def _timed(args, np_, timeout=120, script=None):
    cmd = _cmd(args, np_) if script is None else (
        (MPIRUN + ["-n", str(np_)] if np_ > 1 else []) + [sys.executable, script, *args])
    t = time.monotonic()
    proc = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)
    return proc, time.monotonic() - t


def _hmpnm_lines(proc):
    """Our own lines (mpirun's banners about a non-zero exit aside)."""
    return [line for line in (proc.stdout + proc.stderr).splitlines() if line.startswith("hmpnm")]


def _assert_clean_write_failure(proc, took, what):
    text = proc.stdout + proc.stderr
    assert proc.returncode == 5, text
    assert took < 60, took
    errors = [line for line in _hmpnm_lines(proc) if line.startswith("hmpnm: error:")]
    assert len(errors) == 1, text
    assert what in errors[0] and "MiB free" in errors[0], errors[0]
    assert "Traceback" not in text and "egmentation" not in text and "signal 11" not in text, text


@pytest.mark.parametrize("np_", [1, 2, 3])
def test_disk_full_during_run_h5_writes(disk, tmp_path, np_):
    """The reference case with a snapshot every 20 steps on a 1.5 MB disk: exit code 5 within 60 s,
    one line naming run.h5, ENOSPC and the free space, no traceback and no segfault; with the space
    freed, --restart ends with the uninterrupted run's series bit for bit (same ranks)."""
    fs = disk("1500k")
    out = os.path.join(fs.path, "run")
    args = ["run", REF, "--output", out, "--set", "output.every=20", *SHORT]
    proc, took = _timed(args, np_)
    _assert_clean_write_failure(proc, took, "run.h5: ENOSPC")
    fs.remount("size=40m")
    again = run_cli(["run", "--restart", out], np_=np_)
    assert "restarted from" in again.stdout
    run_cli(["run", REF, "--output", str(tmp_path / "whole"), "--set", "output.every=20", *SHORT], np_=np_)
    assert_same_series(out, tmp_path / "whole")


def test_write_failing_inside_hdf5_one_rank(disk, tmp_path):
    """The free-space check let through (tests/mpi/no_reserve.py): the disk fills inside HDF5's own
    close.  One rank: still one line and exit code 5, no traceback, no segfault at exit (HDF5's exit
    handlers would flush the failed file again); the restart continues."""
    fs = disk("1500k")
    out = os.path.join(fs.path, "run")
    script = os.path.join(ROOT, "tests", "mpi", "no_reserve.py")
    proc, took = _timed(["run", REF, "--output", out, "--set", "output.every=20", *SHORT], 1, script=script)
    _assert_clean_write_failure(proc, took, "run.h5: ENOSPC")
    fs.remount("size=40m")
    run_cli(["run", "--restart", out], np_=1)
    run_cli(["run", REF, "--output", str(tmp_path / "whole"), "--set", "output.every=20", *SHORT], np_=1)
    assert_same_series(out, tmp_path / "whole")


def test_disk_full_during_a_checkpoint(disk, tmp_path):
    """Checkpoints every 40 steps, 2 kept, no snapshots, on a disk with room for about three: the one
    that does not fit is refused before it is written; the previous checkpoint keeps its digest and
    the restart continues from it to the uninterrupted series (2 ranks)."""
    from hmpnm_petsc.io.checkpoint import validate
    fs = disk("900k")
    out = os.path.join(fs.path, "run")
    ck = ["--set", "checkpoint.every_steps=40", "--set", "checkpoint.keep=2", "--set", "output.every=0"]
    proc, took = _timed(["run", REF, "--output", out, *ck, *SHORT], 2)
    _assert_clean_write_failure(proc, took, ".h5.tmp: ENOSPC")
    kept = sorted(f for f in os.listdir(os.path.join(out, "checkpoints")) if f.endswith(".h5"))
    assert kept and not any(f.endswith(".tmp") for f in os.listdir(os.path.join(out, "checkpoints")))
    newest = os.path.join(out, "checkpoints", kept[-1])
    validate(newest)                                     # its digest matches
    assert os.path.basename(newest) in proc.stderr
    fs.remount("size=40m")
    again = run_cli(["run", "--restart", out], np_=2)
    assert f"restarted from {newest}" in again.stdout
    run_cli(["run", REF, "--output", str(tmp_path / "whole"), *ck, *SHORT], np_=2)
    assert_same_series(out, tmp_path / "whole")


def test_read_only_output_at_start_and_mid_run(disk):
    """A read-only file system at the start: one line, exit code 2, nothing written.  One that turns
    read-only mid-run: one line naming EROFS, exit code 5; remounted writable, the restart ends."""
    ro = disk("2m", "ro")
    ro.remount("ro")
    proc, _ = _timed(["run", REF, "--output", os.path.join(ro.path, "run"), *SHORT], 2)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert len([x for x in _hmpnm_lines(proc) if x.startswith("hmpnm: error:")]) == 1
    assert "Traceback" not in proc.stdout + proc.stderr

    fs = disk("40m", "rw")
    out = os.path.join(fs.path, "run")
    cmd = _cmd(["run", REF, "--output", out, "--set", "lattice.n=30", "--set", "output.every=10",
                "--set", "output.progress_seconds=0"], 2)
    job = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not os.path.exists(os.path.join(out, "run.xdmf")) and time.monotonic() < deadline:
        time.sleep(0.1)
    # The run directory turns read-only under the job: a read-only bind mount over it (a remount of
    # the tmpfs itself is refused while the job holds its lock file open for writing).
    subprocess.run(["mount", "--bind", out, out], check=True)
    subprocess.run(["mount", "-o", "remount,bind,ro", out], check=True)
    t = time.monotonic()
    try:
        stdout, stderr = job.communicate(timeout=120)
    finally:
        subprocess.run(["umount", out], check=False)
    proc = subprocess.CompletedProcess(cmd, job.returncode, stdout, stderr)
    _assert_clean_write_failure(proc, time.monotonic() - t, "EROFS")
    run_cli(["run", "--restart", out], np_=2)
    series, _, attrs = read_run(out)
    assert attrs["percolated"] and len(series["step"]) == series["step"][-1]


def _start_stalled(tmp_path, extra):
    """tests/mpi/stall_case.py on 2 ranks (rank 1 stalls at step 30), its output in a file; returns
    (the mpirun process, a function giving the output so far) once the stall has begun."""
    script = os.path.join(ROOT, "tests", "mpi", "stall_case.py")
    cmd = MPIRUN + ["-n", "2", sys.executable, script, "30", "1", "run", REF, "--output", str(tmp_path / "stall"),
                    "--set", "output.progress_seconds=0", *extra]
    log = open(tmp_path / "stall.log", "w")
    job = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=log, stderr=subprocess.STDOUT, text=True)

    def output():
        return (tmp_path / "stall.log").read_text()
    deadline = time.monotonic() + 120
    while "stall:" not in output() and time.monotonic() < deadline and job.poll() is None:
        time.sleep(0.1)
    assert "stall:" in output(), output()
    return job, output


def _ranks_of(job):
    """The rank processes of this mpirun: the stall_case.py processes descending from it."""
    def parent(pid):
        with open(f"/proc/{pid}/stat") as fh:
            return int(fh.read().rsplit(")", 1)[1].split()[1])
    out = subprocess.run(["pgrep", "-f", "^" + sys.executable + " .*stall_case.py"], capture_output=True, text=True)
    mine = []
    for pid in map(int, out.stdout.split()):
        p = pid
        while p > 1 and p != job.pid:
            try:
                p = parent(p)
            except OSError:
                break
        if p == job.pid:
            mine.append(pid)
    return mine


def _end(job):
    """Whatever the test found, nothing of the job outlives it."""
    for pid in _ranks_of(job) if job.poll() is None else []:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    job.kill()
    job.wait()


def test_second_sigterm_ends_a_job_stuck_inside_mpi(tmp_path):
    """Rank 1 waits in a barrier that nobody joins; rank 0 in the step's PETSc collective: no Python
    handler runs on either.  Two SIGTERMs to the ranks end the job within 10 s (the guard process)."""
    job, output = _start_stalled(tmp_path, ["--set", "run.watchdog_seconds=0"])
    try:
        time.sleep(1.0)                              # rank 0 is inside the step's collective by now
        ranks = _ranks_of(job)
        assert len(ranks) == 2, ranks
        for pid in ranks:
            os.kill(pid, signal.SIGTERM)
        time.sleep(0.5)
        t = time.monotonic()
        for pid in ranks:
            os.kill(pid, signal.SIGTERM)
        job.wait(timeout=30)
    finally:
        _end(job)
    out = output()
    assert time.monotonic() - t < 10, out
    assert job.returncode != 0 and "a second SIGTERM/SIGINT: the job ends now" in out, out


def test_watchdog_ends_a_stalled_job(tmp_path):
    """The same stall, no signal: the watchdog (5 s, 5 x the longest step) ends the job, naming the
    phase and the step."""
    t = time.monotonic()
    job, output = _start_stalled(tmp_path, ["--set", "run.watchdog_seconds=5", "--set", "run.watchdog_factor=5"])
    try:
        job.wait(timeout=120)
    finally:
        _end(job)
    out = output()
    assert job.returncode != 0
    assert "watchdog (rank" in out and "in phase 'step' of step 30" in out, out
    assert time.monotonic() - t < 90


def test_sweep_whose_disk_fills(disk, tmp_path):
    """Two groups of a sweep on a 1.5 MB disk: the cases that cannot write are failed with the message
    (exit code 5 recorded), every group stops, summary.csv stays readable, and the sweep exits 5;
    with the space freed, the same command finishes every case."""
    from hmpnm_petsc.jobs.sweep_store import read_summary
    fs = disk("1500k")
    sweep = tmp_path / "full.toml"
    sweep.write_text(f'base = "{REF}"\nranks_per_case = 1\nseeds = [1, 2]\n[set]\n"lattice.n" = 30\n'
                     '"output.every" = 10\n"output.progress_seconds" = 0\n[vary]\n'
                     '"mechanics.confining_stress" = [1000.0, 3000.0]\n')
    out = os.path.join(fs.path, "sweep")
    proc, took = _timed(["sweep", str(sweep), "--output", out], 2, timeout=300)
    assert proc.returncode == 5, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    _, rows = read_summary(os.path.join(out, "summary.csv"))
    assert len(rows) == 4 and any(r["status"] == "failed" for r in rows)
    assert all(r["status"] in ("failed", "pending", "stopped") for r in rows)
    fs.remount("size=60m")
    run_cli(["sweep", str(sweep), "--output", out], np_=2, timeout=900)
    _, rows = read_summary(os.path.join(out, "summary.csv"))
    assert all(r["status"] == "finished" for r in rows), rows
