# Set-up and entry points.  `make demo` and `make test` work on a fresh Debian machine: they install
# the Debian packages that are missing (apt-get as root, else sudo), create .venv from Debian's
# python with --system-site-packages (petsc4py, mpi4py, h5py-mpi come from Debian, never from PyPI),
# install the package into it, then run.
SHELL := /bin/bash
PY_SYS  := /usr/bin/python3
VENV    := .venv
PY      := $(VENV)/bin/python
NP      ?= 2
MPIRUN  := mpirun --allow-run-as-root --oversubscribe
DEB_PKGS := python3-petsc4py python3-mpi4py python3-h5py-mpi openmpi-bin libpetsc-real-dev \
            python3-pytest python3-matplotlib python3-scipy python3-venv python3-setuptools python3-pip \
            paraview python3-paraview xvfb xauth procps python3-rich

.PHONY: setup system-packages demo test test-serial test-mpi bench clean

system-packages:
	@missing=""; for p in $(DEB_PKGS); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

$(VENV)/.installed: pyproject.toml | system-packages
	@test -x $(PY) || $(PY_SYS) -m venv --system-site-packages $(VENV)
	@# --no-deps --no-build-isolation: keep Debian's numpy/h5py/petsc4py (a PyPI numpy breaks petsc4py)
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	@$(PY) scripts/venv_shims.py
	@$(PY) -c "import petsc4py, mpi4py, h5py, numpy, scipy; assert numpy.__file__.startswith('/usr/lib/python3/'), numpy.__file__"
	@# pip must see every requirement of the package as met by Debian's builds
	@! $(PY) -m pip check 2>&1 | grep -iE "hmpnm|numpy|scipy|h5py|mpi4py|petsc4py"
	@touch $@

setup: system-packages $(VENV)/.installed

demo: setup
	@# --overwrite: `make demo` again replaces the previous demo run (a plain hmpnm run would refuse)
	$(MPIRUN) -n $(NP) $(VENV)/bin/hmpnm run runs/reference.toml --output output/reference --overwrite

# meshio, a test-only client of run.xdmf and of `hmpnm export` (tests/test_meshio.py): pure Python,
# from PyPI, --no-deps (its numpy stays Debian's; rich, its one other import, is python3-rich).
MESHIO := meshio==5.3.5

$(VENV)/.test-clients: $(VENV)/.installed
	$(PY) -m pip install -q --no-deps "$(MESHIO)"
	@$(PY) -c "import meshio, numpy; assert numpy.__file__.startswith('/usr/lib/python3/'), numpy.__file__"
	@touch $@

test: setup $(VENV)/.test-clients
	$(PY) -m pytest -q --durations=25 tests

bench: setup
	$(PY) scripts/bench_flow.py

clean:
	rm -rf $(VENV) output *.egg-info
