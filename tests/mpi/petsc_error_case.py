"""A real PETSc error raised inside a collective solve on some ranks only, or on all of them
(run by tests/test_cli.py under mpirun).

``petsc_error_case.py MODE``: MODE "all" makes every rank raise PETSc's error for an unknown PC
type and hand it to errors.solve_failed, which must return the SolverError on every rank (the run
then ends as for any solver failure); MODE "one" makes rank 1 alone raise it while the other ranks
wait inside a collective on another communicator, as they would inside PETSc's solve: the job must
end by itself (exit code 3) with rank 1's one-line message, not hang.
"""
import sys

import petsc4py

petsc4py.init([])
from mpi4py import MPI  # noqa: E402
from petsc4py import PETSc  # noqa: E402

from hmpnm_petsc.core.errors import solve_failed  # noqa: E402

mode = sys.argv[1]
comm = MPI.COMM_WORLD
inner = comm.Dup()                     # PETSc's own duplicate of the user's communicator


def petsc_error():
    pc = PETSc.PC().create(comm=PETSc.COMM_SELF)
    try:
        pc.setType("nosuchpc")
    except PETSc.Error as exc:
        return exc
    finally:
        pc.destroy()
    raise AssertionError("PETSc accepted an unknown PC type")


# The ranks meet first, as they do inside a solve: start-up alone (imports, PETSc's initialisation)
# can leave ranks seconds apart on a loaded machine, longer than the short wait of mode "one".
comm.Barrier()
if mode == "all" or comm.Get_rank() == 1:
    # "all": the default wait (every rank is there at once); "one": 2 s keeps the test short.
    err = solve_failed("test solve", 7, petsc_error(), comm, **({"wait": 2.0} if mode == "one" else {}))
    # One write per message: unbuffered (PYTHONUNBUFFERED), print writes the text and its newline
    # apart, and mpirun's forwarding may put another rank's message between them.
    sys.stdout.write(f"rank {comm.Get_rank()}: {err}\n")
    sys.stdout.flush()
else:
    inner.Barrier()                     # never completes in mode "one": rank 1 is not coming
    print("the barrier completed", flush=True)
