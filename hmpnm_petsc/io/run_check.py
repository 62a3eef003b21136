"""Whether a run.h5 left by a stopped or killed job can be continued by a restart."""
from __future__ import annotations

import os

import h5py

from ..core.config import FORMAT_VERSION


def check_run_file(path: str) -> str | None:
    """Why ``path`` cannot be continued by a restart (None if it can): unreadable or truncated
    (a job killed while writing it), of another format version, or lacking a part.  Every dataset's
    last element and every attribute is read, so damage in the middle of the file is found too,
    and so are the free-space records that a write reads."""
    if not os.path.isfile(path):
        return "it does not exist"
    try:
        with h5py.File(path, "r", locking=False) as h5:
            version = h5.attrs.get("format_version")
            # Version 2 differs only by the views, which the restart adds (io/writer.py).
            if version is None or int(version) not in (2, FORMAT_VERSION):
                return f"it has format version {version}, this program writes {FORMAT_VERSION}"
            # A series added since the file was written is added by the restart (io/writer.py).
            missing = [name for name in ["series/step", "mesh", "fields/initial"] if name not in h5]
            if missing:
                return f"it lacks {', '.join(missing)}"

            def probe(name, obj):
                list(obj.attrs.values())
                if isinstance(obj, h5py.Dataset) and obj.size:
                    obj[tuple(s - 1 for s in obj.shape)]
            h5.visititems(probe)
            # Damaged free-space records (open_h5's reuse_freed_space) let the file open and read
            # but fail the restart's first write; their header is read here (docs/file-format.md,
            # "Free-space records").
            try:
                h5.id.get_freespace()
            except Exception as exc:
                return f"its free-space records cannot be read ({exc})"
    except Exception as exc:            # h5py raises OSError, KeyError, RuntimeError, ... on damage
        return f"it cannot be read ({type(exc).__name__}: {exc})"
    return None
