"""The package's import rule (hmpnm_petsc/__init__.py, docs/architecture.md): layers import only
from themselves and the layers before them, and the PETSc-free modules stay free of PETSc and MPI."""
import ast
import os
import subprocess
import sys

from conftest import ENV, ROOT

PACKAGE = os.path.join(ROOT, "hmpnm_petsc")
LAYERS = ("core", "grid", "physics", "solvers", "io", "jobs")       # then the top: cli
PETSC_FREE = ("core.config", "core.errors", "core.config_doc", "grid.disorder", "physics.pore_scale",
              "physics.contact", "physics.patterns", "io.runfile", "io.plots", "io.export", "io.text_file", "jobs.sweep_file",
              "solvers.forcing")


def _layer(module: str) -> int:
    top = module.split(".")[0]
    return LAYERS.index(top) if top in LAYERS else len(LAYERS)


def _imports():
    """(importing module, imported module) for every relative import in the package, those inside
    functions included."""
    for folder, _, files in os.walk(PACKAGE):
        for name in files:
            if not name.endswith(".py"):
                continue
            path = os.path.join(folder, name)
            module = os.path.relpath(path, PACKAGE)[:-3].replace(os.sep, ".")
            parts = module.split(".")[:-1]
            for node in ast.walk(ast.parse(open(path).read())):
                if isinstance(node, ast.ImportFrom) and node.level:
                    base = parts[:len(parts) - (node.level - 1)]
                    if node.module:
                        yield module, ".".join(base + [node.module])
                    else:
                        for alias in node.names:
                            yield module, ".".join(base + [alias.name])


def test_layers_import_only_downwards():
    found = list(_imports())
    assert len(found) > 50                         # the walk saw the package
    upward = [(m, t) for m, t in found if _layer(t) > _layer(m)]
    assert not upward, f"imports against the layer order {LAYERS}: {upward}"


def test_petsc_free_modules_import_neither_petsc_nor_mpi():
    code = ("import sys, importlib\n"
            f"for m in {PETSC_FREE!r}: importlib.import_module('hmpnm_petsc.' + m)\n"
            "bad = [m for m in sys.modules if m.startswith(('petsc4py', 'mpi4py'))]\n"
            "assert not bad, bad\n")
    proc = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
