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

NOT_SWEPT = {
    "seed": "seeds are given by --seeds (or `seeds =` in the file)",
    "endless": "an endless run never finishes",
}
"""SimConfig fields a sweep cannot set, and why."""
DEFAULT_SEEDS = 10
FILE_KEYS = ("seeds", "fixed", "grid", "baseline")
_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


@dataclasses.dataclass(frozen=True)
class Option:
    """A setting a sweep can fix or vary."""

    name: str
    """Its name in a sweep: the field's, `scp.<field>` for a nested dataclass's."""
    path: tuple[str, ...]
    """The attribute path from `SimConfig` ("scp", "rho0")."""
    type: Any
    """The field's resolved type."""

    def parse(self, raw, where: str):
        """`raw` (a string from the command line, or a TOML value) as a value of this option's type."""
        try:
            return _parse(self.type, raw)
        except ValueError as exc:
            raise ValueError(f"{where}: {self.name}={_show(raw)}: {exc}") from None


def _show(raw) -> str:
    return raw if isinstance(raw, str) else repr(raw)


def _parse(tp, raw):
    origin = typing.get_origin(tp)
    if origin is Literal:
        choices = typing.get_args(tp)
        if raw in choices:
            return raw
        raise ValueError(f"must be one of {', '.join(map(str, choices))}")
    if origin in (Union, types.UnionType):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(inner) == len(typing.get_args(tp)) or len(inner) != 1:
            raise ValueError(f"a sweep cannot set a value of type {tp}")
        if isinstance(raw, str) and raw.lower() == "none":
            return None
        return _parse(inner[0], raw)
    text = raw.strip() if isinstance(raw, str) else None
    number = isinstance(raw, (int, float)) and not isinstance(raw, bool)
    if tp is bool:
        if isinstance(raw, bool) or (text or "").lower() in _TRUE + _FALSE:
            return raw if isinstance(raw, bool) else text.lower() in _TRUE
        raise ValueError("must be true or false")
    if tp is int:
        if (number and isinstance(raw, int)) or (text is not None and re.fullmatch(r"[+-]?\d+", text)):
            return int(raw)
        raise ValueError("must be a whole number")
    if tp is float:
        try:
            value = float(raw) if number or text is not None else None
        except ValueError:
            value = None
        if value is None:
            raise ValueError("must be a number")
        if not math.isfinite(value):
            raise ValueError("must be a finite number")
        return value
    if tp in (str, Path):
        if text:
            return tp(raw)
        raise ValueError("must be a non-empty string" if tp is str else "must be a file path")
    raise ValueError(f"a sweep cannot set a value of type {tp}")


def _fields(cls, prefix: tuple[str, ...]) -> list[Option]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out += _fields(tp, prefix + (f.name,))
        elif not prefix and f.name in NOT_SWEPT:
            continue
        else:
            out.append(Option(".".join(prefix + (f.name,)), prefix + (f.name,), tp))
    return out


@cache
def options() -> dict[str, Option]:
    """Every setting by name (`SimConfig`'s fields, nested ones as `scp.<field>`)."""
    return {o.name: o for o in _fields(SimConfig, ())}


def _aliases() -> dict[str, str]:
    """Other spellings: the flag's (`v-ref`) and, where no other option has it, a nested field's own
    name (`rho0` for `scp.rho0`)."""
    opts = options()
    leaves: dict[str, list[str]] = {}
    for name in opts:
        leaves.setdefault(name.rsplit(".", 1)[-1], []).append(name)
    out = {leaf: names[0] for leaf, names in leaves.items() if len(names) == 1 and leaf not in opts}
    return {**out, **{k.replace("_", "-"): v for k, v in {**out, **{n: n for n in opts}}.items()}}


def option(name: str, where: str) -> Option:
    """The option called `name`, or a ValueError naming it and the closest ones."""
    opts = options()
    key = name.strip()
    key = key if key in opts else _aliases().get(key, key)
    if key in opts:
        return opts[key]
    if key in NOT_SWEPT:
        raise ValueError(f"{where}: {key} cannot be set by a sweep: {NOT_SWEPT[key]}")
    close = list(dict.fromkeys(difflib.get_close_matches(key, list(dict.fromkeys([*opts, *_aliases()])), n=3)))
    hint = f"did you mean {' or '.join(close)}?" if close else f"choose from {', '.join(opts)}"
    raise ValueError(f"{where}: unknown option {name!r} (a run option, a field of SimConfig); {hint}")


def value_text(value) -> str:
    """A value as it appears in a cell's name."""
    if value is None:
        return "none"
    if isinstance(value, bool):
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
    """After each of its runs, refit the run's dataset from scratch with this many restarts
    (fresh_fit.json); 0 = no."""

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
        base = cls.file_parts(grid_file) if grid_file is not None else {}
        axes = dict(base.get("axes", {}))
        for item in grid:
            name, values = _split(item, "--grid")
            opt = option(name, "--grid")
            axes[opt.name] = tuple(opt.parse(v.strip(), "--grid") for v in values.split(",") if v.strip())
        fixed_settings = dict(base.get("fixed", {}))
        fixed_settings.update(_assignments(fixed, "--fixed"))
        base_cell = dict(base.get("baseline", {}))
        base_cell.update(_assignments(baseline, "--baseline"))
        n = seeds if seeds is not None else base.get("seeds", DEFAULT_SEEDS)
        return cls(axes, fixed_settings, n, base_cell)

    @classmethod
    def from_file(cls, path: Path) -> "Study":
        return cls.from_options(grid_file=path)

    @staticmethod
    def file_parts(path: Path) -> dict:
        """{"axes", "fixed", "baseline", "seeds"} of a TOML study file (the module docstring's schema)."""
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
        for key in ("fixed", "grid", "baseline"):
            if not isinstance(data.get(key, {}), dict):
                raise ValueError(f"{path}: {key} must be a table ([{key}])")
        out: dict = {"axes": {}, "fixed": {}, "baseline": {}}
        for name, values in data.get("grid", {}).items():
            where = f"{path} [grid]"
            opt = option(name, where)
            if not isinstance(values, list):
                raise ValueError(f"{where}: {name} must be a list of values, e.g. {name} = [{_show(values)}]")
            out["axes"][opt.name] = tuple(opt.parse(v, where) for v in values)
        for key in ("fixed", "baseline"):
            where = f"{path} [{key}]"
            for name, value in data.get(key, {}).items():
                opt = option(name, where)
                out[key][opt.name] = opt.parse(value, where)
        if "seeds" in data:
            out["seeds"] = data["seeds"]
        return out

    def cells(self) -> list[Cell]:
        """The preset's cells, or every combination of the axes' values, the last axis varying fastest."""
        if self.preset:
            return list(self.preset)
        return [Cell(dict(zip(self.axes, combo))) for combo in itertools.product(*self.axes.values())]

    def reference(self, cell: Cell) -> Cell:
        """The cell `cell` is compared with: the baseline's values on its axes, `cell`'s on the others."""
        if self.preset:
            return cell
        first = {name: values[0] for name, values in self.axes.items()}
        ref = first if not self.baseline else self.baseline
        return Cell({name: ref.get(name, value) for name, value in cell.settings.items()})

    def config(self, cell: Cell, seed: int) -> SimConfig:
        """The run of `cell` with `seed`; a bad combination is a ValueError naming the cell."""
        settings = {**self.fixed, **cell.settings}
        by_parent: dict[tuple[str, ...], dict[str, Any]] = {}
        for name, value in settings.items():
            path = options()[name].path
            by_parent.setdefault(path[:-1], {})[path[-1]] = value
        top = dict(by_parent.pop((), {}))
        try:
            for parent, values in by_parent.items():  # the nested dataclasses (scp)
                top[parent[0]] = dataclasses.replace(getattr(SimConfig(), parent[0]), **values)
            return SimConfig(**top, seed=seed)
        except ValueError as exc:
            raise ValueError(f"sweep cell {cell.name or 'of the fixed settings'}: {exc}") from None

    def describe(self) -> dict:
        """The study as JSON values (sweep.json)."""
        out = {"axes": {k: list(v) for k, v in self.axes.items()}, "fixed": dict(self.fixed), "seeds": self.seeds,
               "baseline": dict(self.baseline) or {k: v[0] for k, v in self.axes.items()}}
        if self.preset:
            out["cells"] = {c.name: dict(c.settings) for c in self.preset}
        return out


def _split(item: str, where: str) -> tuple[str, str]:
    name, sep, value = item.partition("=")
    if not sep or not name.strip():
        raise ValueError(f"{where} {item!r}: expected NAME=VALUE" + ("S (comma-separated)" if where == "--grid" else ""))
    return name.strip(), value


def _assignments(items, where: str) -> dict[str, Any]:
    out = {}
    for item in items:
        name, value = _split(item, where)
        opt = option(name, where)
        out[opt.name] = opt.parse(value.strip(), where)
    return out
