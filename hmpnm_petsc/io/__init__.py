"""Layer 5: files: HDF5 primitives (h5.py), the series layout (series.py), fields (fields.py),
run.xdmf (xdmf.py), the run.h5 writer (writer.py), checkpoints (checkpoint.py), the restart's
check of run.h5 (run_check.py), reading a run file (runfile.py) and its figures (plots.py)."""
