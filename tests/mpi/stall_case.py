"""``hmpnm run ARGS`` with one rank stuck inside MPI at step S (run by tests/test_guard.py).

``stall_case.py S RANK ARGS...``: at the start of step S, rank RANK enters a barrier that no
other rank joins (2 ranks or more): it stays inside MPI_Barrier, where no Python signal handler
runs, and the other ranks wait in the step's first collective.  The guard
process of cli.py (jobs/guard.py) is what must end such a job.
"""
import sys

from hmpnm_petsc import cli

stall_step, stall_rank = int(sys.argv[1]), int(sys.argv[2])


def stalling(step):
    def wrapped(self):
        if self.state.step + 1 == stall_step and self.lat.mpi.Get_rank() == stall_rank:
            sys.stdout.write(f"stall: rank {stall_rank} waits in a barrier alone at step {stall_step}\n")
            sys.stdout.flush()
            # The others are in the step's first PETSc collective, on PETSc's own duplicate of the
            # communicator: this barrier never completes, and no Python runs on this rank meanwhile.
            self.lat.mpi.Barrier()
        return step(self)
    return wrapped


def main():
    from hmpnm_petsc.jobs import guard
    from hmpnm_petsc.jobs.signals import Signals
    Signals.install()
    guard.start()                                       # before MPI, as cli.main does
    import hmpnm_petsc.solvers.simulation as simulation
    simulation.Simulation.step = stalling(simulation.Simulation.step)
    sys.exit(cli.main(sys.argv[3:]))


main()
