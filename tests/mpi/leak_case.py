"""``leak_case.py K OUT -log_view :FILE``: K runs through the Python API whose pressure
preconditioner cannot be set up (-flow_pc_type nosuchpc), then K whose first pressure solve fails
(-flow_ksp_max_it 1), in one process; prints the resident memory [kB] after every tenth run of
each (run by tests/test_api.py, which reads PETSc's own count of created and destroyed objects
from -log_view)."""
import gc
import sys

import petsc4py

petsc4py.init(sys.argv[:1] + sys.argv[3:])
from petsc4py import PETSc  # noqa: E402

import hmpnm_petsc as hp  # noqa: E402
from hmpnm_petsc.core.errors import InputError, SolverError  # noqa: E402
from hmpnm_petsc.jobs.heap import release_freed_memory  # noqa: E402

k, out = int(sys.argv[1]), sys.argv[2]
ref = __file__.rsplit("/tests/", 1)[0] + "/runs/reference.toml"
options = PETSc.Options()


def rss_kb() -> int:
    gc.collect()                   # cycles collected and freed heap given back first: what stays is held
    release_freed_memory()
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS:"))


for option, value, error, name in (("flow_pc_type", "nosuchpc", InputError, "setup"),
                                   ("flow_ksp_max_it", "1", SolverError, "solve")):
    options[option] = value
    for i in range(k):
        try:
            hp.run(ref, output=f"{out}/{name}{i}", lattice_n=12, output_progress_seconds=0, log=f"{out}/log")
            raise AssertionError(f"{name} {i} did not fail")
        except error:
            pass
        if (i + 1) % 10 == 0:
            print(f"rss {name} {i + 1} {rss_kb()}", flush=True)
    del options[option]
