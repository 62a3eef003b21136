"""Whole-or-nothing writes of text files beside a run (run.xdmf, exported .vtu and .pvd): a
reader or a full disk never meets half a file.  No MPI: the serial commands use it too."""
from __future__ import annotations

import os


def replace_text(path: str, text: str) -> None:
    """Write ``path`` through ``path.tmp`` and a rename; if that fails (a full disk), the previous
    file, or none, stays, the temporary is removed, and the OSError is raised."""
    tmp = path + ".tmp"
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except OSError:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
