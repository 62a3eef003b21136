"""Typed, validated run configuration.

A run is described by a TOML file with the sections below; every key has a default equal to the
paper's Table 1 (docs/model.md section 11), so an empty file is the reference case.  Values are SI.
``Config.load(path, overrides)`` reads the file, applies ``section.key=value`` overrides (TOML
syntax for the value, bare words taken as strings), checks every key, type and range, and returns
frozen dataclasses.  Any problem raises :class:`ConfigError` with a message naming the key; the CLI
turns it into one line on rank 0 and exit code 2.
"""
from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field, fields

from .errors import ConfigError  # noqa: F401  (defined with the other input errors; importable from here too)

FORMAT_VERSION = 3          #: run.h5 layout (docs/file-format.md); 2 added /mesh and the quadrilateral run.xdmf, 3 the flat /xdmf views


@dataclass(frozen=True)
class LatticeConfig:
    n: int = 50                     #: pores per side (N^dim pores, (N+1)^dim grains)
    dim: int = 2                    #: 2 (square lattice, the paper) or 3 (cubic lattice, docs/model.md 13)
    grain_radius: float = 1.0e-3    #: a [m]; grain spacing l = 2a
    thickness: float = 0.0          #: out-of-plane thickness t [m]; 0 means 2a (a monolayer)
    disorder: float = 0.3           #: lambda in [0, 1): r ~ U[(1-lambda) a/2, (1+lambda) a/2]
    seed: int = 0                   #: key of the Philox stream of throat apertures


@dataclass(frozen=True)
class FluidsConfig:
    mu_in: float = 1.0e-2           #: invading-fluid viscosity [Pa s]
    mu_def: float = 1.0e-3          #: defending-fluid viscosity [Pa s]
    ift: float = 0.045              #: interfacial tension sigma [N/m]


@dataclass(frozen=True)
class InjectionConfig:
    rate: float = 1.0e-6            #: volumetric injection rate q [m^3/s]


@dataclass(frozen=True)
class MechanicsConfig:
    enabled: bool = True            #: couple the Hertzian block-spring model to the flow
    modulus: float = 5.0e4          #: contact modulus E* [Pa]
    confining_stress: float = 1.0e3  #: sigma0 [Pa]; sets h0 from F(h0) = sigma0 l t
    h0: float = 0.0                 #: initial contraction [m]; 0 means "from confining_stress"
    r_min: float = 0.01             #: aperture floor, as a fraction of a
    r_max: float = 1.0              #: aperture ceiling, as a fraction of a
    k_min: float = 1.0e-6           #: floor stiffness of open contacts, as a fraction of K(h0)
    max_aperture_step: float = 0.01  #: while contacts are open, |dr| <= this * r per step; 0 = no limit
    warn_displacement: float = 0.5  #: warn (once) when a grain has moved by more than this many spacings l
    warn_contraction: float = 0.5   #: warn (once) when a contact overlaps by more than this fraction of a
    shear_ratio: float = 0.0        #: kappa: tangential contact stiffness k_t = kappa K(h0); 0 = axial springs only
    warn_gap: float = 0.5           #: warn (once) when an open contact gapes by more than this many spacings l


@dataclass(frozen=True)
class RunConfig:
    max_steps: int = 0              #: stop after this many steps; 0 = no limit
    end_time: float = 0.0           #: stop when t reaches this [s]; 0 = no limit
    end_volume: float = 0.0         #: stop when the injected volume q t reaches this [m^3]; 0 = no limit
    stop_at_percolation: bool = True    #: stop when the invading fluid reaches the outlet (docs/model.md section 6); false: inject on after breakthrough
    step_rule: str = "event"        #: "event": one pore fills per step; "batched": many (docs/model.md section 4)
    batch_fraction: float = 0.1     #: batched step: dt = fill time of the pore at this rank among the filling
    batch_max_pores: int = 0        #: batched step: fill at most this many pores per step (bounded work per step); 0 = no cap
    walltime: str = ""              #: "HH:MM:SS": checkpoint and exit (code 4) before this wall time
    watchdog_seconds: float = 600.0  #: end a job stalled this long in one phase of a step (and watchdog_factor x its longest so far); 0 = no watchdog
    watchdog_factor: float = 20.0   #: a phase (a step, an output write, a checkpoint) may last this many times its longest so far
    ds_max: float = 1.0             #: cap on the saturation change of any pore in one step
    dt_max: float = 0.0             #: cap on the time step [s]; 0 = no cap


@dataclass(frozen=True)
class SolverConfig:
    flow_rtol: float = 1.0e-12      #: KSP relative tolerance of the pressure solves
    flow_atol: float = 1.0e-13      #: KSP absolute tolerance, as a fraction of q (flux units)
    flow_inexact_rtol: float = 1.0e-4  #: KSP rtol of a step's first loose solve, while the active set changes; 0 = always flow_rtol
    flow_inexact_factor: float = 1.0   #: each later loose solve of the step stops at this factor times the rtol of the one
                                       #: before, never below flow_rtol; 1 = all at flow_inexact_rtol (the batched step on the
                                       #: square lattice is faster with 5e-4 and 0.4: runs/large_1024.toml, docs/model.md section 3)
    flow_pc: str = "auto"           #: pressure preconditioner: "auto" (ml if PETSc has it, else gamg), "gamg", "ml", "hypre"
    flow_pc_rebuild: float = 1.2    #: rebuild the pressure preconditioner (at the next step's first full-tolerance solve)
                                    #: when a step's first full-tolerance solve needs this factor more CG iterations
                                    #: (and 3 more) than the fewest since the last rebuild; 0 = every solve
    max_active_set_iterations: int = 100  #: most pressure solves of the active-set search in one step; beyond that the step fails (docs/model.md section 3)
    mech_atol: float = 1.0e-8       #: Newton stops when the rms force residual per unknown is below this fraction of F(h0)
    mech_pc: str = "chains"         #: mechanics preconditioner on > 1 rank: "chains" (parallel exact chain solve, traffic
                                    #: of the subdomain boundary) or "asm" (whole chains copied to one rank each); 1 rank: exact ILU(0)
    mech_shear_pc: str = "auto"     #: with tangential springs (mechanics.shear_ratio > 0): "mg" (geometric multigrid on the
                                    #: node lattice, Galerkin coarse operators; where N does not halve to a coarse grid of at most
                                    #: 5000 unknowns, ML instead), "ml" (algebraic multigrid), or "auto": "mg" from N = 256 up, "ml" below
    mech_pc_rebuild: float = 1.2    #: with tangential springs (mechanics.shear_ratio > 0): rebuild the kept mechanics
                                    #: preconditioner at the next step when a step needs this factor more CG iterations per
                                    #: Newton iteration (and 3 more) than the fewest since the last rebuild (and once more for a
                                    #: solve that failed with the kept one); 0 = every Newton iteration
    mech_forcing_floor: float = 0.5  #: with tangential springs: each Newton iteration's CG solve stops at least at this
                                    #: fraction of the Newton tolerance over the residual (Eisenstat-Walker's tolerance, floored
                                    #: near convergence); 0 = Eisenstat-Walker alone


@dataclass(frozen=True)
class CheckpointConfig:
    every_steps: int = 0            #: checkpoint every this many steps; 0 = not by steps
    every_seconds: float = 1800.0   #: checkpoint every this many wall-clock seconds; 0 = not by time
    keep: int = 2                   #: number of checkpoints kept (older ones are deleted)
    at_end: bool = True             #: checkpoint when the run ends, so a restart knows it finished


@dataclass(frozen=True)
class OutputConfig:
    every: int = 0                  #: snapshot every this many steps; 0 = none (final fields always)
    precision: str = "double"       #: snapshot fields: "double" (float64) or "single" (float32); checkpoints are always double
    progress_seconds: float = 5.0   #: seconds between rank-0 progress lines; 0 = silent


@dataclass(frozen=True)
class Config:
    lattice: LatticeConfig = field(default_factory=LatticeConfig)
    fluids: FluidsConfig = field(default_factory=FluidsConfig)
    injection: InjectionConfig = field(default_factory=InjectionConfig)
    mechanics: MechanicsConfig = field(default_factory=MechanicsConfig)
    run: RunConfig = field(default_factory=RunConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    # ---------------------------------------------------------------- derived quantities
    @property
    def a(self) -> float:
        """Grain radius a [m]."""
        return self.lattice.grain_radius

    @property
    def t(self) -> float:
        """Out-of-plane thickness t [m]."""
        return self.lattice.thickness

    @property
    def pore_volume(self) -> float:
        """V [m^3]: in 2D (4 - pi) a^2 t, the void between four touching disks; in 3D
        (8 - 4 pi / 3) a^3, the void of one cell of a simple cubic packing of spheres."""
        if self.lattice.dim == 3:
            return (8.0 - 4.0 * math.pi / 3.0) * self.a ** 3
        return (4.0 - math.pi) * self.a ** 2 * self.t

    @property
    def capillary_number(self) -> float:
        """Ca = mu_in q / (sigma N^2 l t) in 2D, mu_in q / (sigma (N l)^2) in 3D: viscous over
        capillary forces (inf when sigma = 0)."""
        n, l = self.lattice.n, 2.0 * self.a
        denom = self.fluids.ift * n * n * l * (l if self.lattice.dim == 3 else self.t)
        return math.inf if denom == 0 else self.fluids.mu_in * self.injection.rate / denom

    # ---------------------------------------------------------------- loading
    @classmethod
    def from_dict(cls, data: dict) -> "Config":
        if not isinstance(data, dict):
            raise ConfigError("configuration must be a table of sections")
        sections = {f.name: f.type for f in fields(cls)}
        kwargs = {}
        for name, table in data.items():
            if name not in sections:
                raise ConfigError(f"unknown section [{name}] (known: {', '.join(sections)})")
            if not isinstance(table, dict):
                raise ConfigError(f"[{name}] must be a table")
            kwargs[name] = _build_section(name, _SECTION_TYPES[name], table)
        cfg = cls(**kwargs)
        cfg = _resolve(cfg)
        _validate(cfg)
        return cfg

    @classmethod
    def load(cls, path: str | None, overrides: list[str] = ()) -> "Config":
        """Read ``path`` (None: defaults only) and apply ``section.key=value`` overrides."""
        text = ""
        if path is not None:
            if not os.path.isfile(path):
                raise ConfigError(f"configuration file not found: {path}")
            try:
                with open(path, encoding="utf-8") as fh:
                    text = fh.read()
            except (OSError, UnicodeError) as exc:
                raise ConfigError(f"cannot read configuration file {path}: {exc}") from None
        return cls.load_text(text, overrides, source=path)

    @classmethod
    def load_text(cls, text: str, overrides: list[str] = (), source: str | None = None) -> "Config":
        """Like :meth:`load`, from TOML text (e.g. the configuration stored in a checkpoint)."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{source + ': ' if source else ''}not valid TOML: {exc}") from None
        for item in overrides:
            _apply_override(data, item)
        return cls.from_dict(data)

    @classmethod
    def from_toml(cls, text: str) -> "Config":
        return cls.load_text(text)

    def replace(self, **sections) -> "Config":
        """A copy with whole sections or ``section_key=value`` pairs changed (for tests, scripts)."""
        data = self.to_dict()
        for key, value in sections.items():
            sec, _, k = key.partition("__")
            if not k:
                raise ConfigError(f"replace() keys are section__key, got {key}")
            data.setdefault(sec, {})[k] = value
        return Config.from_dict(data)

    def to_dict(self) -> dict:
        return {f.name: dataclasses.asdict(getattr(self, f.name)) for f in fields(self)}

    def to_toml(self) -> str:
        """The resolved configuration as TOML text (stored in every output file)."""
        lines = []
        for sec, table in self.to_dict().items():
            lines.append(f"[{sec}]")
            for key, value in table.items():
                lines.append(f"{key} = {_toml_value(value)}")
            lines.append("")
        return "\n".join(lines)


_SECTION_TYPES = {
    "lattice": LatticeConfig, "fluids": FluidsConfig, "injection": InjectionConfig,
    "mechanics": MechanicsConfig, "run": RunConfig, "solver": SolverConfig,
    "checkpoint": CheckpointConfig, "output": OutputConfig,
}


def parse_walltime(text: str) -> float:
    """Seconds of an "HH:MM:SS" (or "MM:SS", "SS") wall-time limit; 0 for ""."""
    if not text:
        return 0.0
    parts = text.split(":")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"walltime must be HH:MM:SS, got {text!r}") from None
    if len(values) > 3 or any(v < 0 for v in values):
        raise ConfigError(f"walltime must be HH:MM:SS, got {text!r}")
    seconds = 0.0
    for v in values:
        seconds = 60.0 * seconds + v
    return seconds


def _build_section(name, typ, table):
    known = {f.name: f for f in fields(typ)}
    values = {}
    for key, value in table.items():
        if key not in known:
            raise ConfigError(f"unknown key {name}.{key} (known: {', '.join(known)})")
        values[key] = _coerce(f"{name}.{key}", known[key].type, value)
    return typ(**values)


def _coerce(where, typ, value):
    typ = {"int": int, "float": float, "bool": bool, "str": str}.get(typ, typ)
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, got {value!r}")
        return value
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported type {typ}")  # pragma: no cover


def _resolve(cfg: Config) -> Config:
    """Fill the 'derived' defaults (thickness = 2a) so the stored config is explicit."""
    lat = cfg.lattice
    if lat.thickness == 0.0 and lat.grain_radius > 0:
        cfg = dataclasses.replace(cfg, lattice=dataclasses.replace(lat, thickness=2.0 * lat.grain_radius))
    return cfg


def _validate(cfg: Config) -> None:
    def need(cond, key, what):
        if not cond:
            raise ConfigError(f"{key} {what}, got {_get(cfg, key)!r}")

    need(cfg.lattice.n >= 4, "lattice.n", "must be >= 4")
    need(cfg.lattice.dim in (2, 3), "lattice.dim", "must be 2 or 3")
    need(cfg.lattice.grain_radius > 0, "lattice.grain_radius", "must be > 0")
    need(cfg.lattice.thickness > 0, "lattice.thickness", "must be > 0")
    need(0.0 <= cfg.lattice.disorder < 1.0, "lattice.disorder", "must be in [0, 1)")
    need(0 <= cfg.lattice.seed < 2 ** 63, "lattice.seed", "must be in [0, 2^63)")
    need(cfg.fluids.mu_in > 0, "fluids.mu_in", "must be > 0")
    need(cfg.fluids.mu_def > 0, "fluids.mu_def", "must be > 0")
    need(cfg.fluids.ift >= 0, "fluids.ift", "must be >= 0")
    need(cfg.injection.rate > 0, "injection.rate", "must be > 0")
    need(cfg.mechanics.modulus > 0, "mechanics.modulus", "must be > 0")
    need(cfg.mechanics.confining_stress >= 0, "mechanics.confining_stress", "must be >= 0")
    need(cfg.mechanics.h0 >= 0, "mechanics.h0", "must be >= 0")
    need(0 < cfg.mechanics.r_min < cfg.mechanics.r_max, "mechanics.r_min", "must be in (0, r_max)")
    need(cfg.mechanics.k_min > 0, "mechanics.k_min", "must be > 0")
    need(cfg.mechanics.max_aperture_step >= 0, "mechanics.max_aperture_step", "must be >= 0")
    m, lat = cfg.mechanics, cfg.lattice
    if m.enabled:
        need(m.confining_stress > 0 or m.h0 > 0, "mechanics.confining_stress",
             "must be > 0 (or mechanics.h0 > 0) when mechanics is enabled")
        need(m.h0 < 2 * lat.grain_radius, "mechanics.h0", "must be below the grain spacing 2a")
    need(m.r_max >= 0.5 * (1 + lat.disorder), "mechanics.r_max",
         f"must be >= (1 + disorder)/2 = {0.5 * (1 + lat.disorder):g} (the largest drawn radius, in a)")
    need(m.r_min <= 0.5 * (1 - lat.disorder), "mechanics.r_min",
         f"must be <= (1 - disorder)/2 = {0.5 * (1 - lat.disorder):g} (the smallest drawn radius, in a)")
    need(cfg.run.max_steps >= 0, "run.max_steps", "must be >= 0")
    need(cfg.run.end_time >= 0, "run.end_time", "must be >= 0")
    need(cfg.run.end_volume >= 0, "run.end_volume", "must be >= 0")
    need(cfg.run.step_rule in ("event", "batched"), "run.step_rule", "must be 'event' or 'batched'")
    need(0 <= cfg.run.batch_fraction <= 1, "run.batch_fraction", "must be in [0, 1]")
    need(cfg.run.batch_max_pores >= 0, "run.batch_max_pores", "must be >= 0 (0: no cap)")
    need(0 < cfg.run.ds_max <= 1, "run.ds_max", "must be in (0, 1]")
    try:
        parse_walltime(cfg.run.walltime)
    except ConfigError as exc:
        raise ConfigError(f"run.{exc}") from None
    need(cfg.run.watchdog_seconds >= 0, "run.watchdog_seconds", "must be >= 0 (0: no watchdog)")
    need(cfg.run.watchdog_factor >= 1, "run.watchdog_factor", "must be >= 1")
    need(cfg.checkpoint.every_steps >= 0, "checkpoint.every_steps", "must be >= 0")
    need(cfg.checkpoint.every_seconds >= 0, "checkpoint.every_seconds", "must be >= 0")
    need(cfg.checkpoint.keep >= 1, "checkpoint.keep", "must be >= 1")
    need(cfg.run.dt_max >= 0, "run.dt_max", "must be >= 0")
    need(0 < cfg.solver.flow_rtol < 1, "solver.flow_rtol", "must be in (0, 1)")
    need(cfg.solver.flow_atol > 0, "solver.flow_atol", "must be > 0")
    need(0 <= cfg.solver.flow_inexact_rtol < 1, "solver.flow_inexact_rtol", "must be in [0, 1)")
    need(0 < cfg.solver.flow_inexact_factor <= 1, "solver.flow_inexact_factor", "must be in (0, 1]")
    need(cfg.solver.flow_pc in ("auto", "gamg", "ml", "hypre"), "solver.flow_pc",
         "must be 'auto', 'gamg', 'ml' or 'hypre'")
    need(cfg.solver.flow_pc_rebuild == 0 or cfg.solver.flow_pc_rebuild >= 1, "solver.flow_pc_rebuild",
         "must be 0 (rebuild at every solve) or >= 1")
    need(0 < cfg.solver.mech_atol < 1, "solver.mech_atol", "must be in (0, 1)")
    need(cfg.solver.mech_pc in ("chains", "asm"), "solver.mech_pc", 'must be "chains" or "asm"')
    need(cfg.solver.mech_shear_pc in ("auto", "mg", "ml"), "solver.mech_shear_pc", 'must be "auto", "mg" or "ml"')
    need(cfg.solver.mech_pc_rebuild == 0 or cfg.solver.mech_pc_rebuild >= 1, "solver.mech_pc_rebuild",
         "must be 0 (rebuild at every Newton iteration) or >= 1")
    need(0 <= cfg.solver.mech_forcing_floor < 1, "solver.mech_forcing_floor", "must be in [0, 1)")
    need(cfg.solver.max_active_set_iterations >= 1, "solver.max_active_set_iterations", "must be >= 1")
    need(cfg.output.every >= 0, "output.every", "must be >= 0")
    need(cfg.output.precision in ("double", "single"), "output.precision", "must be 'double' or 'single'")
    need(cfg.mechanics.warn_displacement > 0, "mechanics.warn_displacement", "must be > 0")
    need(cfg.mechanics.warn_contraction > 0, "mechanics.warn_contraction", "must be > 0")
    need(cfg.mechanics.shear_ratio >= 0, "mechanics.shear_ratio", "must be >= 0")
    need(cfg.mechanics.warn_gap > 0, "mechanics.warn_gap", "must be > 0")
    need(cfg.output.progress_seconds >= 0, "output.progress_seconds", "must be >= 0")


def _get(cfg, key):
    sec, k = key.split(".")
    return getattr(getattr(cfg, sec), k)


def _apply_override(data: dict, item: str) -> None:
    key, sep, raw = item.partition("=")
    if not sep or "." not in key:
        raise ConfigError(f"--set expects section.key=value, got {item!r}")
    sec, _, k = key.strip().partition(".")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()          # a bare word: a string, e.g. step_rule=event
    table = data.setdefault(sec, {})
    if not isinstance(table, dict):
        raise ConfigError(f"[{sec}] must be a table")
    table[k] = value


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(value)  # pragma: no cover
