"""The sweep file: a study of many cases, read and expanded into its cases (``hmpnm sweep``).

The sweep file (TOML)::

    base = "../runs/reference.toml"      # the case every run starts from, relative to this file
                                         # (or a list of run files: the cases then vary over them)
    ranks_per_case = 1                   # k: COMM_WORLD is split into P / k groups of k ranks
    seeds = [1, 2, 3]                    # shorthand for a varied lattice.seed
    zip = false                          # true: pair the [vary] lists instead of their product
    [set]                                # overrides of every case
    "lattice.n" = 64
    [vary]                               # lists, one value per case (product, or zipped)
    "fluids.mu_in" = [1e-4, 1e-3, 1e-2]
"""
from __future__ import annotations

import itertools
import os
import tomllib
from dataclasses import dataclass

from ..core.config import Config, _toml_value
from ..core.errors import ConfigError, InputError

SWEEP_KEYS = ("base", "ranks_per_case", "seeds", "zip", "set", "vary")


class SweepError(InputError):
    """A sweep file or sweep directory that cannot be used (exit code 2)."""


@dataclass(frozen=True)
class Case:
    index: int
    name: str               #: directory name under DIR/cases
    values: tuple           #: ((dotted key, value), ...) of the varied keys, lattice.seed included
    n: int                  #: number of pores (N^dim), for largest-first order
    base: str               #: the run file it starts from
    stem: str | None = None  #: the run file's name when the sweep varies over several
    former: str | None = None  #: the name this program gave it before names were shortened (floats as repr)

    @property
    def overrides(self) -> list[str]:
        return [f"{k}={_toml_value(v)}" for k, v in self.values]


@dataclass(frozen=True)
class Sweep:
    bases: tuple            #: absolute paths of the base run files
    ranks_per_case: int
    fixed: tuple            #: ((dotted key, value), ...) of [set]
    varied: tuple           #: the varied dotted keys, in order (lattice.seed last when seeds given)
    cases: tuple
    text: str               #: the sweep file as given (kept in DIR/sweep.toml)

    def overrides(self, case: Case) -> list[str]:
        return [f"{k}={_toml_value(v)}" for k, v in self.fixed] + case.overrides


def _label(value, digits: int | None = None) -> str:
    """A value in a case's name: floats with ``digits`` significant digits (repr without)."""
    if isinstance(value, float):
        if digits is None:
            text = repr(value)
        else:
            short = f"{value:.{digits}g}"                      # 5e+01
            plain = repr(float(short))                         # 50.0
            plain = plain[:-2] if plain.endswith(".0") else plain
            text = plain if len(plain) <= len(short) else short
    else:
        text = str(value).lower() if isinstance(value, bool) else str(value)
    return "".join(c if c.isalnum() or c in ".-+" else "-" for c in text)


def _digits(values) -> int | None:
    """The significant digits of a key's floats in case names (None: no floats): the fewest that
    give every value to 1 part in 1000 and still tell the values apart."""
    floats = sorted({v for v in values if isinstance(v, float)})
    if not floats:
        return None
    close = lambda v, d: abs(float(f"{v:.{d}g}") - v) <= 1e-3 * abs(v)
    for digits in range(1, 18):
        if all(close(v, digits) for v in floats) and len({_label(v, digits) for v in floats}) == len(floats):
            return digits
    return None


def load(path: str) -> Sweep:
    """Read and check a sweep file; every case's configuration is validated before anything runs."""
    if not os.path.isfile(path):
        raise SweepError(f"sweep file not found: {path}")
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
        data = tomllib.loads(text)
    except (OSError, UnicodeError) as exc:
        raise SweepError(f"cannot read sweep file {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML: {exc}") from None
    unknown = [k for k in data if k not in SWEEP_KEYS]
    if unknown:
        raise SweepError(f"{path}: unknown key {unknown[0]!r} (known: {', '.join(SWEEP_KEYS)})")
    given = data.get("base")
    bases = [given] if isinstance(given, str) else given
    if not isinstance(bases, list) or not bases or not all(isinstance(b, str) for b in bases):
        raise SweepError(f"{path}: 'base' (the run file every case starts from, or a list of them) must be "
                         f"given as a string or a list of strings")
    bases = [os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(path)), b)) for b in bases]
    for b in bases:
        if not os.path.isfile(b):
            raise SweepError(f"{path}: base run file not found: {b}")
    stems = [os.path.splitext(os.path.basename(b))[0] for b in bases]
    if len(set(stems)) != len(stems):
        raise SweepError(f"{path}: two base run files of one name: {', '.join(stems)}")
    k = data.get("ranks_per_case", 1)
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise SweepError(f"{path}: ranks_per_case must be an integer >= 1, got {k!r}")
    zipped = data.get("zip", False)
    if not isinstance(zipped, bool):
        raise SweepError(f"{path}: zip must be true or false, got {zipped!r}")
    fixed = data.get("set", {})
    vary = data.get("vary", {})
    for name, table in (("set", fixed), ("vary", vary)):
        if not isinstance(table, dict):
            raise SweepError(f"{path}: [{name}] must be a table of \"section.key\" = value")
        for key in table:
            if key.count(".") != 1:
                raise SweepError(f"{path}: [{name}] key {key!r} must be a quoted \"section.key\"")
    for key, values in vary.items():
        if not isinstance(values, list) or not values:
            raise SweepError(f"{path}: [vary] {key!r} must be a non-empty list, got {values!r}")
        if key in fixed:
            raise SweepError(f"{path}: {key!r} is both in [set] and in [vary]")
    seeds = data.get("seeds")
    if seeds is not None:
        if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool)
                                                             for s in seeds):
            raise SweepError(f"{path}: seeds must be a non-empty list of integers, got {seeds!r}")
        if "lattice.seed" in vary or "lattice.seed" in fixed:
            raise SweepError(f"{path}: give the seeds either as 'seeds' or as lattice.seed, not both")
    keys = list(vary)
    if zipped:
        lengths = {len(v) for v in vary.values()}
        if len(lengths) > 1:
            raise SweepError(f"{path}: zip = true needs [vary] lists of one length, got "
                             + ", ".join(f"{k}: {len(v)}" for k, v in vary.items()))
        combos = list(zip(*vary.values())) if vary else [()]
    else:
        combos = list(itertools.product(*vary.values())) if vary else [()]
    if seeds is not None:
        combos = [c + (s,) for c in combos for s in seeds]
        keys.append("lattice.seed")
    fixed_items = tuple(fixed.items())
    cases = []
    index = 0
    # Names: the shortest form of each value that tells it from the key's other values
    # (rate=2.95e-08, not repr's 2.9491199999999997e-08), the index first keeping them unique.
    digits = {key: _digits([c[i] for c in combos]) for i, key in enumerate(keys)}
    for base, stem in zip(bases, stems):
        for combo in combos:
            values = tuple(zip(keys, combo))
            head = f"{index:03d}" + (f"_{stem}" if len(bases) > 1 else "")
            name = head + "".join(f"_{key.split('.')[1]}={_label(v, digits[key])}" for key, v in values)
            former = head + "".join(f"_{key.split('.')[1]}={_label(v)}" for key, v in values)
            try:
                overrides = [f"{key}={_toml_value(v)}" for key, v in fixed_items + values]
            except TypeError:
                bad = next(f"{key} = {v!r}" for key, v in fixed_items + values
                           if not isinstance(v, (bool, int, float, str)))
                raise SweepError(f"{path}: {bad} is no number, boolean or string") from None
            cases.append(_case(path, index, name, base, stem if len(bases) > 1 else None, values, overrides,
                               former if former != name else None))
            index += 1
    varied = (("base",) if len(bases) > 1 else ()) + tuple(keys)
    return Sweep(tuple(bases), k, fixed_items, varied, tuple(cases), text)


def _case(path, index, name, base, stem, values, overrides, former=None) -> Case:
    try:
        cfg = Config.load(base, overrides)
    except ConfigError as exc:
        raise SweepError(f"{path}: case {name}: {exc}") from None
    except TypeError as exc:
        raise SweepError(f"{path}: case {name}: a value that is no TOML scalar ({exc})") from None
    return Case(index, name, values, cfg.lattice.n ** cfg.lattice.dim, base, stem, former)
