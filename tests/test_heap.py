"""Freed heap memory goes back to the operating system (hmpnm_petsc/heap.py)."""
import os
import subprocess
import sys

import pytest

from hmpnm_petsc.jobs import heap
from hmpnm_petsc.jobs.controller import Controller
from hmpnm_petsc.solvers import simulation
from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.lattice import Lattice

# In a fresh interpreter, so that the allocator's state is known: with glibc's mapping threshold
# fixed at 64 MiB (mallopt M_MMAP_THRESHOLD = -3), 200 arrays of 1 MiB come from the heap, and the
# last one pins the heap's top, so freeing the others leaves ~199 MiB of holes that free() keeps.
_HOLES = r"""
import ctypes
import numpy as np
from hmpnm_petsc.jobs import heap
ctypes.CDLL(None).mallopt(-3, 64 << 20)
def rss():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmRSS")) / 1024
blocks = [np.ones(1 << 17) for _ in range(200)]
pin = blocks[-1]; del blocks[:-1]
before = rss()
released = heap.release_freed_memory()
print(released, before - rss())
"""


@pytest.mark.skipif(heap._malloc_trim is None, reason="no malloc_trim in this C library (not glibc)")
def test_release_returns_the_holes_below_the_heap_top():
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MALLOC_", "GLIBC_TUNABLES"))}
    out = subprocess.run([sys.executable, "-c", _HOLES], capture_output=True, text=True, check=True,
                         env=env).stdout.split()
    assert out[0] == "True"
    assert float(out[1]) > 150, f"only {out[1]} MiB released of ~199 MiB of holes"


def test_a_run_trims_every_trim_every_steps(monkeypatch):
    """The controller's hook (a 24 x 24 reference-physics run, 23 steps: trims after steps 10, 20)."""
    calls = []
    cfg = Config.load(None, ["lattice.n=24", "output.progress_seconds=0"])
    lat = Lattice(cfg)
    sim = simulation.Simulation(cfg, lat)
    monkeypatch.setattr(heap, "release_freed_memory", lambda: calls.append(sim.state.step) or True)
    try:
        Controller(sim).run(steps=2 * heap.TRIM_EVERY + 3)
    finally:
        sim.destroy()
        lat.destroy()
    assert calls == [heap.TRIM_EVERY, 2 * heap.TRIM_EVERY]
