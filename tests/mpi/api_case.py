"""``api_case.py OUT1 OUT2 ARGS``: two runs of the reference case through the Python API in one
process (under mpirun or not), with ``lattice_n`` = ARGS (run by tests/test_api.py)."""
import sys

import hmpnm_petsc as hp

first, second, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
ref = sys.argv[4]
for out in (first, second):
    run = hp.run(ref, output=out, lattice_n=n, output_progress_seconds=0)
    assert not run.stopped and run.summary["percolated"], run
