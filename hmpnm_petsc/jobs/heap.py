"""Giving freed heap memory back to the operating system during a long run.

glibc's ``free`` returns memory to the system only from the top of the heap (and for blocks it
mapped on their own, below a threshold that rises as blocks are freed: after the first few,
arrays of a few MiB come from the heap too). Long-lived blocks made between a step's
temporaries - a rebuilt preconditioner's hierarchy, its copy of the matrix - leave the freed
space below them in place, and as later temporaries land in different holes the process's
resident memory creeps towards the heap's whole size: at N = 1024 on 2 ranks, late in the run,
each rank's resident memory rose by ~0.6 MiB per step, with ~830 MiB in use in a 1.44 GiB heap.
``malloc_trim(0)`` hands the whole free pages inside the heap back; they are mapped again (zero
pages) when reused, so it is done every :data:`TRIM_EVERY` steps, not after each: that bounds
the creep to what a few steps add (docs/performance-notes.md, "Growth along a run").

Nothing computed depends on it: where it is unavailable (another C library) it does nothing.
"""

import ctypes

#: Steps between trims. At N = 50 on 1 rank a trim costs ~0.2 ms (3 % of a 6 ms step if done
#: every step); at N = 512 on 2 ranks 1.4-2.6 ms of a 1-2 s step.
TRIM_EVERY = 10

try:
    _malloc_trim = ctypes.CDLL(None).malloc_trim      # glibc; the symbol of the running process
    _malloc_trim.argtypes, _malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
except (OSError, AttributeError, TypeError):      # no such symbol, or no C library to ask
    _malloc_trim = None


def release_freed_memory() -> bool:
    """Return the whole free pages of this process's heap to the operating system.  True if
    the C library could (glibc: and some memory was released)."""
    return bool(_malloc_trim(0)) if _malloc_trim is not None else False


def after_step(step: int) -> None:
    """The per-step hook: trim every :data:`TRIM_EVERY` steps (local to the rank; no communication)."""
    if step % TRIM_EVERY == 0:
        release_freed_memory()
