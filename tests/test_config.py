"""Configuration: defaults = paper Table 1, overrides, and one clear message + exit 2 for bad input."""
import math
import os

import pytest

from hmpnm_petsc.core.config import Config, ConfigError

from conftest import ROOT, run_cli


def test_defaults_are_table_1():
    cfg = Config.load(None)
    assert cfg.lattice.n == 50 and cfg.a == 1e-3 and cfg.t == 2e-3 and cfg.lattice.disorder == 0.3
    assert cfg.fluids.mu_in == 1e-2 and cfg.fluids.mu_def == 1e-3 and cfg.fluids.ift == 0.045
    assert cfg.injection.rate == 1e-6 and cfg.mechanics.modulus == 5e4
    assert cfg.mechanics.confining_stress == 1e3
    assert math.isclose(cfg.pore_volume, (4 - math.pi) * 1e-6 * 2e-3)


def test_reference_file_equals_defaults_but_seed():
    cfg = Config.load(os.path.join(ROOT, "runs", "reference.toml"))
    ref = Config.load(None, ["lattice.seed=1", "output.every=100"])
    assert cfg == ref


def test_override_and_roundtrip():
    cfg = Config.load(None, ["lattice.n=24", "fluids.mu_in=1e-5", "run.step_rule=event",
                             "mechanics.enabled=true"])
    assert cfg.lattice.n == 24 and cfg.fluids.mu_in == 1e-5 and cfg.mechanics.enabled
    assert Config.from_toml(cfg.to_toml()) == cfg
    # thickness follows the grain radius unless given
    assert Config.load(None, ["lattice.grain_radius=2e-3"]).t == 4e-3


BAD = [
    (["nosuch.key=1"], "unknown section [nosuch]"),
    (["lattice.nn=1"], "unknown key lattice.nn"),
    (["lattice.n=3"], "lattice.n must be >= 4"),
    (["lattice.n=1.5"], "lattice.n must be an integer"),
    (["lattice.disorder=1.0"], "lattice.disorder must be in [0, 1)"),
    (["lattice.disorder=-0.1"], "lattice.disorder must be in [0, 1)"),
    (["fluids.mu_in=-1e-3"], "fluids.mu_in must be > 0"),
    (["fluids.mu_def=0"], "fluids.mu_def must be > 0"),
    (["injection.rate=0"], "injection.rate must be > 0"),
    (["lattice.grain_radius=-1e-3"], "lattice.grain_radius must be > 0"),
    (["lattice.thickness=-1"], "lattice.thickness must be > 0"),
    (["fluids.ift=-0.01"], "fluids.ift must be >= 0"),
    (["fluids.ift=\"x\""], "fluids.ift must be a number"),
    (["run.stop_at_percolation=1"], "run.stop_at_percolation must be true or false"),
    (["solver.flow_inexact_factor=0"], "solver.flow_inexact_factor must be in (0, 1]"),
    (["solver.flow_inexact_factor=1.5"], "solver.flow_inexact_factor must be in (0, 1]"),
]


@pytest.mark.parametrize("sets,message", BAD)
def test_bad_values_raise(sets, message):
    with pytest.raises(ConfigError) as exc:
        Config.load(None, sets)
    assert message in str(exc.value)


def _cli_bad(tmp_path, sets, np_):
    args = ["run", os.path.join(ROOT, "runs", "reference.toml"), "--output", str(tmp_path / "o")]
    for s in sets:
        args += ["--set", s]
    return run_cli(args, np_=np_, check=False, timeout=120)


@pytest.mark.parametrize("np_", [1, 2])
@pytest.mark.parametrize("sets,message", BAD)
def test_bad_input_cli_exit_2(tmp_path, sets, message, np_):
    proc = _cli_bad(tmp_path, sets, np_)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stderr.count(message) == 1, proc.stderr          # printed once, by rank 0
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "o" / "run.h5").exists()              # ended before any solve


@pytest.mark.parametrize("np_", [1, 2])
def test_missing_file_and_bad_toml(tmp_path, np_):
    proc = run_cli(["run", str(tmp_path / "nope.toml")], np_=np_, check=False, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("configuration file not found") == 1
    bad = tmp_path / "bad.toml"
    bad.write_text("[lattice\nn = 3\n")
    proc = run_cli(["run", str(bad)], np_=np_, check=False, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("not valid TOML") == 1
    assert "Traceback" not in proc.stderr


def test_every_case_file_is_valid():
    """runs/*.toml are what users start from: each must load and pass validation."""
    import glob
    files = sorted(glob.glob(os.path.join(ROOT, "runs", "*.toml")))
    assert len(files) >= 10
    for path in files:
        Config.load(path)
    assert Config.load(os.path.join(ROOT, "runs", "large_1024.toml")).run.step_rule == "batched"


def test_every_sweep_file_is_valid():
    """runs/sweeps/*.toml load with every case validated."""
    import glob
    from hmpnm_petsc.jobs.sweep_file import load
    files = sorted(glob.glob(os.path.join(ROOT, "runs", "sweeps", "*.toml")))
    assert files
    for path in files:
        assert load(path).cases
