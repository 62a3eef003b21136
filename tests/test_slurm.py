"""scripts/slurm_job.sh, the batch script docs/running.md shows, driven by stand-ins for srun, squeue
and sbatch (no SLURM here): a part that finishes, and one stopped by its time limit that checkpoints
and submits the next part, which then continues the run to its end."""
import os
import stat
import subprocess
import sys

import pytest

from conftest import ENV, ROOT, read_run

pytestmark = pytest.mark.mpi          # every test here runs the code under mpirun

SCRIPT = os.path.join(ROOT, "scripts", "slurm_job.sh")


def _fake_slurm(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    tools = {
        # srun launches the ranks of `srun hmpnm ARGS`: here mpirun on 2 of them
        "srun": f'shift; exec mpirun --allow-run-as-root --oversubscribe -n 2 {sys.executable} -m hmpnm_petsc.cli "$@"\n',
        "squeue": 'echo "00:10:05"\n',                         # 10 min 5 s limit: no --walltime of its own
        "sbatch": f'echo "$@" >> {tmp_path}/submitted\n',
    }
    for name, body in tools.items():
        path = bin_dir / name
        path.write_text("#!/bin/bash\n" + body)
        path.chmod(path.stat().st_mode | stat.S_IEXEC)
    return dict(ENV, PATH=f"{bin_dir}{os.pathsep}{ENV['PATH']}", SLURM_JOB_ID="1")


@pytest.mark.mpi
def test_slurm_script_chains_parts_to_the_end(tmp_path):
    env = _fake_slurm(tmp_path)
    out = tmp_path / "run"
    case = ["--set", "lattice.n=30", "--set", "output.progress_seconds=0"]
    first = subprocess.run(["bash", SCRIPT, "runs/reference.toml", str(out), *case, "--walltime", "00:00:01"],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert first.returncode == 4, first.stdout + first.stderr
    assert "submitting the next part" in first.stdout
    submitted = (tmp_path / "submitted").read_text().split()
    assert submitted[:2] == [SCRIPT, "runs/reference.toml"] and str(out) in submitted
    assert not read_run(out)[2]["percolated"]
    second = subprocess.run(["bash", SCRIPT, "runs/reference.toml", str(out), *case], cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "restarted from" in second.stdout and "finished" in second.stdout
    assert read_run(out)[2]["percolated"]
    assert len((tmp_path / "submitted").read_text().splitlines()) == 1     # nothing more submitted
