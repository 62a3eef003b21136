"""Make Debian's builds count as installed for pip, inside the project's venv (run by the Makefile).

The venv is made with ``--system-site-packages`` so that petsc4py, mpi4py, numpy, scipy and h5py
come from Debian, built against its PETSc, Open MPI and HDF5.  pip sees most of them under their
own names, but Debian registers h5py as ``h5py.-debian-h5py-mpi`` and ``h5py.-debian-h5py-serial``,
so ``pip check`` would call the package's ``h5py`` requirement unmet and a plain ``pip install``
would fetch a PyPI h5py without MPI.  For every requirement of pyproject.toml that imports but
has no distribution of its name, this writes a metadata-only ``<name>-<version>.dist-info`` into
the venv (no files of its own), with the version of the module that imports.
"""
import importlib
import importlib.metadata as md
import os
import re
import sys
import sysconfig
import tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULE = {"petsc4py": "petsc4py", "mpi4py": "mpi4py", "numpy": "numpy", "scipy": "scipy", "h5py": "h5py"}


def main() -> int:
    if sys.prefix == sys.base_prefix:
        print("venv_shims.py: not inside a virtual environment; nothing done", file=sys.stderr)
        return 1
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as fh:
        requirements = tomllib.load(fh)["project"]["dependencies"]
    site = sysconfig.get_paths()["purelib"]
    for req in requirements:
        name = re.match(r"[A-Za-z0-9_.-]+", req).group(0)
        try:
            md.version(name)
            continue                      # pip sees it already
        except md.PackageNotFoundError:
            pass
        module = importlib.import_module(MODULE.get(name, name))
        version = module.__version__
        info = os.path.join(site, f"{name}-{version}.dist-info")
        os.makedirs(info, exist_ok=True)
        with open(os.path.join(info, "METADATA"), "w") as fh:
            fh.write(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n"
                     f"Summary: Debian's {name} ({os.path.dirname(module.__file__)}), registered for pip\n")
        with open(os.path.join(info, "INSTALLER"), "w") as fh:
            fh.write("hmpnm-venv-shim\n")
        open(os.path.join(info, "RECORD"), "w").close()
        print(f"venv_shims.py: {name} {version} from {os.path.dirname(module.__file__)} registered for pip")
    return 0


if __name__ == "__main__":
    sys.exit(main())
