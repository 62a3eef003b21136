"""``hmpnm ARGS`` with the free-space check of every write let through (run by
tests/test_disk_full.py): a full disk is then met inside HDF5's own writes and close, the path a
quota or another writer filling the disk takes."""
import sys

import hmpnm_petsc.io.h5 as h5
from hmpnm_petsc import cli

h5.RESERVE = -10 ** 12
sys.exit(cli.main(sys.argv[1:]))
