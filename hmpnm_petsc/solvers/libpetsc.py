"""PETSc functions that petsc4py 3.18 does not wrap, called in the libpetsc petsc4py itself runs on
(ctypes): the in-place value writes of aij_values.py, the preconditioner lag of the mechanics
SNES (mechanics.py) and what its line search will try first (hertz_network.py).  Everything here
is optional: where the library cannot be reached, the callers fall back to what petsc4py offers
(``None`` is returned)."""
from __future__ import annotations

import ctypes

import numpy as np
from petsc4py import PETSc

from ..core.errors import SolverError

_LIB = None


def libpetsc():
    """The libpetsc this process has loaded (the one petsc4py links), or None."""
    global _LIB
    if _LIB is None:
        _LIB = False
        try:
            with open("/proc/self/maps") as maps:
                paths = [line.split()[-1] for line in maps if "/libpetsc" in line and ".so" in line]
            if paths:
                lib = ctypes.CDLL(paths[0])
                for name in ("MatMPIAIJGetSeqAIJ", "MatSeqAIJGetArray", "MatSeqAIJRestoreArray", "MatGetInfo"):
                    getattr(lib, name).restype = ctypes.c_int
                _LIB = lib
        except (OSError, AttributeError):
            _LIB = False
    return _LIB or None


def snes_lag_setter(solver: str):
    """``set(snes, lag, step)``: SNESSetLagPreconditioner, or None where the library (or the
    function) cannot be reached; the preconditioner is then rebuilt at every Newton iteration, as
    PETSc's default.  A failure is a SolverError of ``solver`` at ``step``."""
    lib = libpetsc()
    if lib is None or not hasattr(lib, "SNESSetLagPreconditioner"):
        return None
    fn = lib.SNESSetLagPreconditioner
    fn.restype = ctypes.c_int
    int_type = ctypes.c_int64 if np.dtype(PETSc.IntType).itemsize == 8 else ctypes.c_int32

    def set_lag(snes: PETSc.SNES, lag: int, step: int) -> None:
        if fn(ctypes.c_void_p(snes.handle), int_type(lag)) != 0:
            raise SolverError(solver, step, "SNESSetLagPreconditioner failed", f"lag {lag}")
    return set_lag


def line_search_probe(snes: PETSc.SNES):
    """``probe()``: (type, lambda) of ``snes``'s line search as it stands (SNESLineSearchGetType,
    SNESLineSearchGetLambda: the step length it tries first), or None where the library (or a
    function) cannot be reached; it is asked anew each time, since options may change it."""
    lib = libpetsc()
    names = ("SNESGetLineSearch", "SNESLineSearchGetType", "SNESLineSearchGetLambda")
    if lib is None or not all(hasattr(lib, n) for n in names):
        return None
    get_ls, get_type, get_lambda = (getattr(lib, n) for n in names)
    for fn in (get_ls, get_type, get_lambda):
        fn.restype = ctypes.c_int

    def probe():
        ls, name, lam = ctypes.c_void_p(), ctypes.c_char_p(), ctypes.c_double()
        if (get_ls(ctypes.c_void_p(snes.handle), ctypes.byref(ls)) != 0
                or get_type(ls, ctypes.byref(name)) != 0 or get_lambda(ls, ctypes.byref(lam)) != 0):
            return None
        return (name.value or b"").decode(), lam.value
    return probe
