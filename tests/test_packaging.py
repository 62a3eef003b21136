"""What pip knows about the package: its run-time requirements, met by Debian's builds in the venv."""
import importlib.metadata as md
import re
import subprocess
import sys

import pytest

REQUIRED = {"numpy", "scipy", "h5py", "mpi4py", "petsc4py"}


def test_requirements_are_declared():
    reqs = md.requires("hmpnm_petsc") or []
    names = {re.match(r"[A-Za-z0-9_.-]+", r).group(0).lower() for r in reqs if "extra ==" not in r}
    assert names == REQUIRED
    extras = {r for r in reqs if "extra ==" in r}
    assert any(r.startswith("matplotlib") and "plot" in r for r in extras)
    assert any(r.startswith("pytest") and "test" in r for r in extras)


@pytest.mark.skipif(sys.prefix == sys.base_prefix, reason="checks the Makefile's venv (make test runs in it)")
def test_pip_check_accepts_debians_builds():
    proc = subprocess.run([sys.executable, "-m", "pip", "check"], capture_output=True, text=True, timeout=120)
    ours = [ln for ln in (proc.stdout + proc.stderr).splitlines()
            if re.search("hmpnm|" + "|".join(REQUIRED), ln, re.I)]
    assert ours == [], ours
    for name in REQUIRED:                      # and they are Debian's, not PyPI's
        assert __import__(name).__file__.startswith(("/usr/lib/python3/", "/usr/lib/petsc/")), name
