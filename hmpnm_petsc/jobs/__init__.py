"""Layer 6: running: the controller of a run (controller.py), one batch job from request to exit
code (job.py), signals (signals.py), the run directory and its lock (rundir.py), freed heap
(heap.py), sweeps (sweep_file.py, sweep_store.py, sweep.py)."""
