"""A replay file's columns, derived from the fields of the dataclasses it records.

`Table(cls, prefix)` lays out one column per field of `cls` (its type hints), the fields of a nested
dataclass flattened under `prefix.field`, and is filled with one row per `add`. A column's dtype
follows its field's type:

| field | column | None |
|---|---|---|
| float | float64 | NaN |
| int | int32 | -1 |
| bool | int8 | -1 |
| str (a Literal too) | int32, its index in the file's strings | -1 |
| np.ndarray, tuple | float32, padded with NaN along the first axis, and `.rows` (int32) its length | rows -1 |
| a dataclass | its own columns, and one bool column `prefix.field` where it may be None | False |

So a field that may be None is never NaN (a float), negative (an int) or an empty-string name where
it is not None. A field of another type cannot be laid out; the class that records it leaves it out
(`skip`) and writes it by hand.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Callable

import numpy as np

_SCALARS = {float: np.float64, int: np.int32, bool: np.int8, str: np.int32}
_ARRAYS = (np.ndarray, tuple)


class Strings:
    """Strings by index: the names and messages a file holds once each."""

    def __init__(self) -> None:
        self.index: dict[str, int] = {}

    def __call__(self, text: str) -> int:
        return self.index.setdefault(text, len(self.index))

    def array(self) -> np.ndarray:
        return np.array(list(self.index) or [""], dtype=str)


def _field_type(hint) -> tuple[Any, bool]:
    """(the field's type without None, whether it may be None); a Literal of names is str."""
    optional = False
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        optional = len(args) < len(typing.get_args(hint))
        hint = args[0] if len(args) == 1 else hint
    if typing.get_origin(hint) is typing.Literal:
        return str, optional
    return typing.get_origin(hint) or hint, optional


@dataclasses.dataclass(frozen=True)
class _Field:
    name: str
    column: str
    type: Any
    optional: bool
    table: "Table | None"


class Table:
    """The columns of `cls`'s fields (but `skip`), one row per `add`; `read` makes the object back."""

    def __init__(self, cls, prefix: str, skip: tuple[str, ...] = (), optional: bool = False) -> None:
        self.cls, self.prefix, self.optional = cls, prefix, optional
        hints = typing.get_type_hints(cls)
        self.fields: list[_Field] = []
        for f in dataclasses.fields(cls):
            if f.name in skip:
                continue
            kind, may_be_none = _field_type(hints[f.name])
            column = f"{prefix}.{f.name}"
            if dataclasses.is_dataclass(kind):
                table = Table(kind, column, optional=may_be_none)
            elif kind in _SCALARS or kind in _ARRAYS:
                table = None
            else:
                raise TypeError(f"{cls.__name__}.{f.name}: a {hints[f.name]} has no column; skip it and write it by hand")
            self.fields.append(_Field(f.name, column, kind, may_be_none, table))
        self._present: list[bool] = []
        self._values: dict[str, list] = {f.column: [] for f in self.fields if f.table is None}

    def columns(self) -> list[str]:
        """Every array name this table writes."""
        out = [self.prefix] if self.optional else []
        for f in self.fields:
            if f.table is not None:
                out += f.table.columns()
            else:
                out += [f.column, f"{f.column}.rows"] if f.type in _ARRAYS else [f.column]
        return out

    def add(self, obj) -> None:
        """One row: the fields of `obj` (None: an absent row of an optional table)."""
        self._present.append(obj is not None)
        for f in self.fields:
            value = None if obj is None else getattr(obj, f.name)
            if f.table is not None:
                f.table.add(value)
            else:
                self._values[f.column].append(value)

    def arrays(self, strings: Strings) -> dict[str, np.ndarray]:
        """The columns of the rows added so far, by array name."""
        out = {self.prefix: np.array(self._present, dtype=bool)} if self.optional else {}
        for f in self.fields:
            values = self._values.get(f.column)
            if f.table is not None:
                out.update(f.table.arrays(strings))
            elif f.type in _ARRAYS:
                out[f.column], out[f"{f.column}.rows"] = _padded(values)
            else:
                to = strings if f.type is str else f.type
                out[f.column] = np.array([-1 if v is None and f.type is not float else
                                          np.nan if v is None else to(v) for v in values], dtype=_SCALARS[f.type])
        return out

    def reader(self, a: dict[str, np.ndarray], strings: list[str]) -> Callable[..., Any]:
        """`read(i, **other_fields)`: the object of row i (None where an optional table's row is
        absent), from the arrays `a` of a file."""
        present = a[self.prefix] if self.optional else None
        parts = []
        for f in self.fields:
            if f.table is not None:
                parts.append((f.name, f.table.reader(a, strings)))
            elif f.type in _ARRAYS:
                parts.append((f.name, _array_reader(a[f.column], a[f"{f.column}.rows"], f.type)))
            else:
                parts.append((f.name, _scalar_reader(a[f.column].tolist(), f.type, f.optional, strings)))

        def read(i: int, **other):
            if present is not None and not present[i]:
                return None
            return self.cls(**{name: get(i) for name, get in parts}, **other)

        return read


def _padded(values: list) -> tuple[np.ndarray, np.ndarray]:
    """float32 rows padded with NaN along their first axis, and each one's length (-1: None)."""
    arrays = [None if v is None else np.asarray(v, dtype=np.float64) for v in values]
    shaped = [v for v in arrays if v is not None and len(v)]
    tail = shaped[0].shape[1:] if shaped else ()
    longest = max((len(v) for v in shaped), default=0)
    out = np.full((len(values), longest, *tail), np.nan, dtype=np.float32)
    rows = np.full(len(values), -1, dtype=np.int32)
    for i, v in enumerate(arrays):
        if v is not None:
            rows[i] = len(v)
            if len(v):
                out[i, : len(v)] = v
    return out, rows


def _array_reader(column: np.ndarray, rows: np.ndarray, kind) -> Callable[[int], Any]:
    def get(i: int):
        n = int(rows[i])
        if n < 0:
            return None
        v = column[i, :n].astype(np.float64)
        if kind is tuple:
            return tuple(map(tuple, v.tolist())) if v.ndim > 1 else tuple(v.tolist())
        return v

    return get


def _scalar_reader(column: list, kind, optional: bool, strings: list[str]) -> Callable[[int], Any]:
    def get(i: int):
        v = column[i]
        if kind is float:
            return None if optional and v != v else float(v)
        if optional and v < 0:
            return None
        return strings[v] if kind is str else kind(v)

    return get
