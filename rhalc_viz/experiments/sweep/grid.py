"""What a sweep runs: a `Study` (fixed settings, the grid's axes, the seeds, the baseline cell)
from the command line or a TOML file, and its cells.

A setting is any `SimConfig` field, or a field of one of its nested dataclasses (`scp.rho0`, also
`rho0`); the names and the types come from `dataclasses.fields`, so a field added to `SimConfig`
can be swept without a change here. Values are parsed by the field's type (Literal choices,
Optional with `none`, bool, int, float, str, Path). The TOML schema (`--grid-file`):

    seeds = 20                          # optional; --seeds overrides it
    [fixed]                             # settings of every run
    scenario = "online-al"
    [grid]                              # the axes: a list of values each
    objective = ["logdet", "marginal", "variance"]
    horizon = [5, 10, 20]
    [baseline]                          # optional: the reference cell's values on some axes
    objective = "logdet"

Each cell is compared with the cell that has the baseline's values on the baseline's axes and its
own on the others (default baseline: the first value of every axis).
"""

from __future__ import annotations

import dataclasses
import difflib
import itertools
import math
import re
import types
import typing
from functools import cache
from pathlib import Path
from typing import Any, Literal, Union

from ...sim.config import SimConfig

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

NOT_SWEPT = {"seed": "seeds are given by --seeds (or `seeds =` in the file)",
             "endless": "an endless run never finishes"}
"""SimConfig fields a sweep cannot set, and why."""
DEFAULT_SEEDS = 10
FILE_KEYS = ("seeds", "fixed", "grid", "baseline")
TABLES = ("grid", "fixed", "baseline")
"""The tables of a study file, as --grid, --fixed and --baseline on the command line."""
_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")
PARSE_ERRORS = {bool: "must be true or false", int: "must be a whole number", float: "must be a number",
                str: "must be a non-empty string", Path: "must be a file path"}


def _show(raw) -> str:
    return raw if isinstance(raw, str) else repr(raw)


def _parse(tp, raw):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        if raw in args:
            return raw
        raise ValueError(f"must be one of {', '.join(map(str, args))}")
    inner = [a for a in args if a is not type(None)]
    if origin in (Union, types.UnionType) and len(inner) == 1 < len(args):  # Optional
        return None if isinstance(raw, str) and raw.lower() == "none" else _parse(inner[0], raw)
    text = raw.strip() if isinstance(raw, str) else None
    number = isinstance(raw, (int, float)) and not isinstance(raw, bool)
    if tp is bool and (isinstance(raw, bool) or (text or "").lower() in _TRUE + _FALSE):
        return raw if isinstance(raw, bool) else text.lower() in _TRUE
    if tp is int and ((number and isinstance(raw, int)) or re.fullmatch(r"[+-]?\d+", text or "")):
        return int(raw)
    if tp is float and (number or text is not None):
        try:
            value = float(raw)
        except ValueError:
            raise ValueError("must be a number") from None
        if not math.isfinite(value):
            raise ValueError("must be a finite number")
        return value
    if tp in (str, Path) and text:
        return tp(raw)
    raise ValueError(PARSE_ERRORS.get(tp, f"a sweep cannot set a value of type {tp}"))


def _fields(cls, prefix: str = "") -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out.update(_fields(hints[f.name], f"{prefix}{f.name}."))
        elif prefix or f.name not in NOT_SWEPT:
            out[prefix + f.name] = hints[f.name]
    return out


@cache
def options() -> dict[str, Any]:
    """Every setting's type by its name (`SimConfig`'s fields, nested ones as `scp.<field>`)."""
    return _fields(SimConfig)


@cache
def _spellings() -> dict[str, str]:
    """Every spelling -> its option's name: the name, the flag's (`v-ref`) and, where no other option
    has it, a nested field's own name (`rho0` for `scp.rho0`)."""
    leaves = [name.rsplit(".", 1)[-1] for name in options()]
    names = {**{leaf: n for leaf, n in zip(leaves, options()) if leaves.count(leaf) == 1}, **{n: n for n in options()}}
    return {**names, **{k.replace("_", "-"): v for k, v in names.items()}}


def option(name: str, where: str) -> str:
    """The name of the option spelt `name`, or a ValueError naming it and the closest ones."""
    key = name.strip()
    if key in _spellings():
        return _spellings()[key]
    if key in NOT_SWEPT:
        raise ValueError(f"{where}: {key} cannot be set by a sweep: {NOT_SWEPT[key]}")
    close = difflib.get_close_matches(key, list(_spellings()), n=3)
    hint = f"did you mean {' or '.join(close)}?" if close else f"choose from {', '.join(options())}"
    raise ValueError(f"{where}: unknown option {name!r} (a run option, a field of SimConfig); {hint}")


def value_text(value) -> str:
    """A value as it appears in a cell's name."""
    if value is None or isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        short = f"{value:g}"
        return short if float(short) == value else repr(value)
    if isinstance(value, Path):
        return value.stem or str(value)
    return str(value)


@dataclasses.dataclass(frozen=True)
class Cell:
    """One combination of the axes' values, or one named cell of a preset (`Study.preset`)."""

    settings: dict[str, Any]
    """Axis name -> value, in the order of the axes."""
    title: str | None = None
    """A preset cell's folder name ("online-al-marginal"); a grid's cells are named by their settings."""
    label: str | None = None
    """How messages name the cell ("online-al (objective marginal)"); default: its name."""
    fresh_restarts: int = 0
    """After each run, refit its dataset from scratch with this many restarts (fresh_fit.json); 0 = no."""

    @property
    def name(self) -> str:
        """Its folder name: the title, or name=value for each axis, joined by ','."""
        text = self.title or ",".join(f"{k}={value_text(v)}" for k, v in self.settings.items())
        return re.sub(r"[^A-Za-z0-9=,.+_-]", "_", text)


@dataclasses.dataclass(frozen=True)
class Study:
    """A sweep: the settings of every run, the axes of the grid, the seeds and the baseline."""

    axes: dict[str, tuple]
    """Option name -> its values, in the order given."""
    fixed: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Option name -> value, for every run."""
    seeds: int = DEFAULT_SEEDS
    """Seeds 0 .. seeds - 1 for every cell."""
    baseline: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The reference cell's values on some axes; the others are each cell's own."""
    preset: tuple[Cell, ...] = ()
    """Named cells instead of a grid (`reproduce`'s runs); each is its own reference."""

    def __post_init__(self) -> None:
        if not self.axes and not self.preset:
            raise ValueError("the grid is empty: give at least one axis, e.g. --grid gamma=0,10 "
                             "(or a [grid] table in --grid-file)")
        for name, values in self.axes.items():
            if not values:
                raise ValueError(f"--grid {name}: no values; give them as {name}=V1,V2")
            if len(set(map(value_text, values))) != len(values):
                raise ValueError(f"--grid {name}: a value is given twice ({', '.join(map(value_text, values))})")
            if name in self.fixed:
                raise ValueError(f"{name} is both fixed (--fixed / [fixed]) and an axis of the grid; drop one")
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"--seeds must be a whole number >= 1, got {self.seeds!r}")
        for name, value in self.baseline.items():
            if name not in self.axes:
                raise ValueError(f"--baseline {name}: not an axis of the grid ({', '.join(self.axes)})")
            if value not in self.axes[name]:
                raise ValueError(f"--baseline {name}={value_text(value)}: not a value of that axis "
                                 f"({', '.join(map(value_text, self.axes[name]))})")
        names = [c.name for c in self.cells()]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"two cells of the grid get the folder name {twice[0]}: files on an axis need "
                             "distinct names (a file is named by its stem)")
        for cell in self.cells():
            self.config(cell, 0)  # every cell is a valid configuration before anything runs

    @classmethod
    def from_options(cls, grid=(), fixed=(), baseline=(), seeds: int | None = None,
                     grid_file: Path | None = None) -> "Study":
        """From the command line (`NAME=V1,V2` axes, `NAME=V` fixed and baseline settings), added to
        (and overriding) `grid_file`'s."""
        file = _study_file(grid_file) if grid_file is not None else {}
        parts = {key: {**file.get(key, {}), **_parsed(items, f"--{key}", key == "grid")}
                 for key, items in zip(TABLES, (grid, fixed, baseline))}
        seeds = file.get("seeds", DEFAULT_SEEDS) if seeds is None else seeds
        return cls(parts["grid"], parts["fixed"], seeds, parts["baseline"])

    def cells(self) -> list[Cell]:
        """The preset's cells, or every combination of the axes' values, the last axis varying fastest."""
        if self.preset:
            return list(self.preset)
        return [Cell(dict(zip(self.axes, combo))) for combo in itertools.product(*self.axes.values())]

    def reference(self, cell: Cell) -> Cell:
        """The cell `cell` is compared with: the baseline's values on its axes, `cell`'s on the others."""
        if self.preset:
            return cell
        ref = self._baseline()
        return Cell({name: ref.get(name, value) for name, value in cell.settings.items()})

    def config(self, cell: Cell, seed: int) -> SimConfig:
        """The run of `cell` with `seed`; a bad combination is a ValueError naming the cell."""
        top: dict[str, Any] = {}
        nested: dict[str, dict[str, Any]] = {}
        for name, value in {**self.fixed, **cell.settings}.items():
            *parent, field = name.split(".")
            (nested.setdefault(parent[0], {}) if parent else top)[field] = value
        try:
            for name, values in nested.items():  # the nested dataclasses (scp)
                top[name] = dataclasses.replace(getattr(SimConfig(), name), **values)
            return SimConfig(**top, seed=seed)
        except ValueError as exc:
            raise ValueError(f"sweep cell {cell.name or 'of the fixed settings'}: {exc}") from None

    def _baseline(self) -> dict[str, Any]:
        """The baseline's values: the given ones, or the first value of every axis."""
        return dict(self.baseline) or {name: values[0] for name, values in self.axes.items()}

    def describe(self) -> dict:
        """The study as JSON values (sweep.json)."""
        out = {"axes": {k: list(v) for k, v in self.axes.items()}, "fixed": dict(self.fixed), "seeds": self.seeds,
               "baseline": self._baseline()}
        if self.preset:
            out["cells"] = {c.name: dict(c.settings) for c in self.preset}
        return out


def _study_file(path: Path) -> dict:
    """The parsed tables and the seeds of a TOML study file (the module docstring's schema)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"--grid-file {path}: cannot read it ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    for key in data:
        if key not in FILE_KEYS:
            raise ValueError(f"{path}: unknown key {key!r}; a study file has {', '.join(FILE_KEYS)}")
    for key in TABLES:
        if not isinstance(data.get(key, {}), dict):
            raise ValueError(f"{path}: {key} must be a table ([{key}])")
    parts = {key: _parsed(data.get(key, {}).items(), f"{path} [{key}]", key == "grid") for key in TABLES}
    return {**parts, "seeds": data.get("seeds", DEFAULT_SEEDS)}


def _parsed(items, where: str, axis: bool) -> dict[str, Any]:
    """A file table's (name, value) pairs, or the command line's `NAME=VALUE` (on an axis `NAME=V1,V2`),
    as option name -> parsed value; an axis's value is a list (a tuple parsed)."""
    out = {}
    for item in items:
        if isinstance(item, str):  # from the command line
            name, sep, raw = item.partition("=")
            if not sep or not name.strip():
                raise ValueError(f"{where} {item!r}: expected NAME=VALUE" + ("S (comma-separated)" if axis else ""))
            name, raw = name.strip(), [v.strip() for v in raw.split(",") if v.strip()] if axis else raw.strip()
        else:
            name, raw = item
        key = option(name, where)
        if axis and not isinstance(raw, list):
            raise ValueError(f"{where}: {name} must be a list of values, e.g. {name} = [{_show(raw)}]")
        out[key] = tuple(_value(key, v, where) for v in raw) if axis else _value(key, raw, where)
    return out


def _value(name: str, raw, where: str):
    """`raw` (a string from the command line, or a TOML value) as a value of option `name`'s type."""
    try:
        return _parse(options()[name], raw)
    except ValueError as exc:
        raise ValueError(f"{where}: {name}={_show(raw)}: {exc}") from None
