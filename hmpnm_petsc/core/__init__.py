"""Layer 1: the run configuration (config.py) and the errors that end a run with an exit code (errors.py)."""
