"""Layer 2: the lattice: the disorder draw and throat numbering (disorder.py, numpy only), the
distributed DMDAs and index maps (lattice.py), reductions over ranks (reductions.py)."""
