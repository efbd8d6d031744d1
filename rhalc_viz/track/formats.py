"""Track files: the TOML segment list, the F1TENTH / TUM centre-line CSV, and the shipped tracks.

The readers return plain values (a ``SegmentFile``, a ``CentreLine``) and never a ``Track``: the
``Track.from_*`` constructors in ``geometry`` call them, so this module does not import
``geometry``. Every error is a ``TrackFileError`` that names the file, the line and the field.

The shipped tracks are the files of the package ``rhalc_viz.tracks``, which is the repository's
top-level ``tracks/`` folder installed as package data (``pyproject.toml``); ``importlib.resources``
finds it in an editable install, a wheel, and from any working directory.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as the `tomli` package
    import tomli as tomllib

__all__ = [
    "TRACKS_PACKAGE",
    "CentreLine",
    "Segment",
    "SegmentFile",
    "TrackFileError",
    "available_tracks",
    "check_suffix",
    "read_centreline_csv",
    "read_segment_file",
    "resolve_track",
    "shipped_tracks_dir",
]

TRACKS_PACKAGE = "rhalc_viz.tracks"
"""The package that carries the shipped tracks (the repository's ``tracks/`` folder)."""

# suffix -> format; of two files with one name, the first suffix here wins in available_tracks
_SUFFIXES = {".toml": "segment list", ".csv": "F1TENTH/TUM centre line"}
_CSV_COLUMNS = ("x_m", "y_m", "w_tr_right_m", "w_tr_left_m")
_CSV_HEADER = "# " + ", ".join(_CSV_COLUMNS)
_MIN_CSV_POINTS = 4
_TOML_TOP_KEYS = ("name", "half_width", "half_width_left", "half_width_right", "close",
                  "close_tol", "start", "heading_deg", "segment")
_TOML_SEGMENT_KEYS = ("length", "radius", "angle_deg")


class TrackFileError(ValueError):
    """A track file (or segment list) that cannot be read, with where and what was expected.

    The message reads ``<file>:<line>: <field>: <what is wrong>; expected <what>``, leaving out the
    parts that do not apply.
    """

    def __init__(
        self,
        what: str,
        expected: str,
        *,
        file: str | Path | None = None,
        line: int | None = None,
        field: str | None = None,
    ) -> None:
        self.what = what
        """What is wrong."""
        self.expected = expected
        """What was expected instead (and how to fix it)."""
        self.file = None if file is None else str(file)
        """The file, if the error comes from one."""
        self.line = line
        """1-based line number in the file, where one applies."""
        self.field = field
        """The column or TOML field, e.g. ``w_tr_left_m`` or ``segment[3].radius``."""
        location = ":".join(str(x) for x in (self.file, line) if x is not None)
        parts = [p for p in (location, field) if p]
        super().__init__(": ".join([*parts, f"{what}; expected {expected}"]))


@dataclass(frozen=True)
class Segment:
    """One piece of a segment-list track: a straight or a circular arc."""

    length: float
    """Arc length of the piece in metres (> 0)."""
    radius: float | None = None
    """Signed radius in metres: None for a straight, > 0 turns left, < 0 turns right."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.length) and self.length > 0):
            raise ValueError(f"Segment length {self.length!r} m; expected a finite length > 0")
        if self.radius is not None and not (math.isfinite(self.radius) and self.radius != 0):
            raise ValueError(
                f"Segment radius {self.radius!r} m; expected a finite non-zero signed radius "
                "(+ turns left) or None for a straight"
            )

    @property
    def curvature(self) -> float:
        """Signed curvature 1/radius (0 for a straight)."""
        return 0.0 if self.radius is None else 1.0 / self.radius

    @property
    def angle(self) -> float:
        """Signed heading change over the piece in radians: length / radius."""
        return self.length * self.curvature


# ---- the shipped tracks ---------------------------------------------------------------------


def shipped_tracks_dir() -> Path:
    """The folder of the shipped tracks, wherever the package is installed."""
    try:
        folder = resources.files(TRACKS_PACKAGE)
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            f"the shipped tracks (package {TRACKS_PACKAGE}) are not installed; install rhalc_viz "
            "(`pip install .`, or `pip install -e .` again in a checkout whose install predates them)"
        ) from None
    return Path(str(folder))  # a folder on disk: pip unpacks wheels; an editable install maps tracks/


def available_tracks() -> dict[str, Path]:
    """Shipped tracks: name (file stem) -> file in ``shipped_tracks_dir()`` (a .toml wins over a .csv)."""
    folder = shipped_tracks_dir()
    found: dict[str, Path] = {}
    for suffix in _SUFFIXES:
        for path in sorted(folder.glob(f"*{suffix}")):
            found.setdefault(path.stem, path)
    return dict(sorted(found.items()))


def resolve_track(name_or_path: str | Path) -> Path:
    """The file of a shipped track by name (e.g. "ucb", "upenn") or of a path to a track file.

    A ``str`` that names a shipped track means that track even if a file of that name exists in
    the working directory; a ``Path`` is always a path.
    """
    tracks = available_tracks()
    key = str(name_or_path)
    if not isinstance(name_or_path, Path) and key in tracks:
        return tracks[key]
    path = Path(name_or_path)
    if path.is_file():
        return path
    if path.suffix.lower() in _SUFFIXES or len(path.parts) > 1:
        raise FileNotFoundError(f"{path}: no such track file")
    raise TrackFileError(
        f"unknown track {key!r}",
        f"one of {', '.join(sorted(tracks)) or '(none found)'} (files in {shipped_tracks_dir()}) "
        f"or a path to a {'/'.join(_SUFFIXES)} file",
    )


def check_suffix(path: Path) -> str:
    """The suffix of a track file in lower case, ``.toml`` (segment list) or ``.csv`` (centre line)."""
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        known = ", ".join(f"{k} ({v})" for k, v in _SUFFIXES.items())
        raise TrackFileError(f"unknown track file suffix {path.suffix or '(none)'!r}",
                             f"one of {known}", file=path)
    return suffix


# ---- F1TENTH / TUM centre-line CSV ----------------------------------------------------------


@dataclass(frozen=True)
class CentreLine:
    """The rows of a centre-line CSV, the loop not repeated."""

    points: np.ndarray
    """Centre-line points (N, 2) in file order, in metres, consecutive points distinct."""
    w_left: np.ndarray
    """Half width to the left border at each point (N,), in metres, > 0."""
    w_right: np.ndarray
    """Half width to the right border at each point (N,), in metres, > 0."""


def read_centreline_csv(path: Path) -> CentreLine:
    """The points and half widths of an F1TENTH / TUM CSV, with located errors.

    Rows are ``x_m, y_m, w_tr_right_m, w_tr_left_m``; a ``#`` line naming these columns before the
    first row may reorder them, other ``#`` lines and blank lines are skipped. A last row repeating
    the first is dropped.
    """
    columns: tuple[str, ...] = _CSV_COLUMNS
    header_seen = False
    rows: list[tuple[int, list[float]]] = []
    with path.open(encoding="utf-8") as f:
        for number, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line:
                continue
            if line.startswith("#"):
                names = tuple(name.strip() for name in line.lstrip("#").split(","))
                if not rows and not header_seen and ("x_m" in names or "y_m" in names):
                    columns, header_seen = _csv_header(names, path, number), True
                continue
            rows.append((number, _csv_row(line, columns, path, number)))
    if len(rows) >= 2 and rows[-1][1][:2] == rows[0][1][:2]:
        rows.pop()  # an explicitly closed loop: the last row repeats the first
    if len(rows) < _MIN_CSV_POINTS:
        raise TrackFileError(f"{len(rows)} centre-line points",
                             f"at least {_MIN_CSV_POINTS} rows of {', '.join(columns)}", file=path)
    table = np.array([values for _, values in rows])
    index = {name: i for i, name in enumerate(columns)}
    points = table[:, [index["x_m"], index["y_m"]]]
    step = np.linalg.norm(np.diff(points, axis=0, append=points[:1]), axis=1)
    if np.any(step == 0):
        i = int(np.argmax(step == 0))
        raise TrackFileError("the point repeats the previous one" if i + 1 < len(rows) else
                             "the last point repeats the first", "distinct consecutive points",
                             file=path, line=rows[(i + 1) % len(rows)][0])
    return CentreLine(points, w_left=table[:, index["w_tr_left_m"]],
                      w_right=table[:, index["w_tr_right_m"]])


def _csv_header(names: tuple[str, ...], path: Path, number: int) -> tuple[str, ...]:
    """The column order a header comment gives, checked to name every column."""
    missing = [c for c in _CSV_COLUMNS if c not in names]
    if missing:
        raise TrackFileError(f"missing column {', '.join(missing)}", f"the header {_CSV_HEADER!r}",
                             file=path, line=number, field="header")
    return names


def _csv_row(line: str, columns: tuple[str, ...], path: Path, number: int) -> list[float]:
    """One data row: finite numbers, positive half widths."""
    cells = [c.strip() for c in line.split(",")]
    if len(cells) != len(columns):
        raise TrackFileError(f"{len(cells)} columns", f"{len(columns)} columns "
                             f"({', '.join(columns)}), comma-separated", file=path, line=number)
    values = []
    for name, cell in zip(columns, cells):
        try:
            value = float(cell)
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise TrackFileError(f"{cell!r} is not a finite number", "a decimal number in metres",
                                 file=path, line=number, field=name)
        if name.startswith("w_") and value <= 0:
            raise TrackFileError(f"half width {cell} is not positive", "a half width > 0 in metres",
                                 file=path, line=number, field=name)
        values.append(value)
    return values


# ---- TOML segment list ----------------------------------------------------------------------


@dataclass(frozen=True)
class SegmentFile:
    """The contents of a TOML segment list: the arguments of ``Track.from_segments``."""

    name: str
    """Track name: the ``name`` field, or the file stem."""
    segments: tuple[Segment, ...]
    """The straights and arcs in file order (at least one)."""
    half_width: tuple[float, float]
    """(w_left, w_right) in metres."""
    start: tuple[float, float]
    """Start point (x, y) in metres."""
    heading: float
    """Start heading in radians."""
    close: bool
    """Append the closing straight (and check that the list closes)."""
    close_tol: float
    """Closing tolerance in metres and radians."""
    close_line: int | None
    """Line of the ``close`` field, where an error about closing the loop points (None: absent)."""


def read_segment_file(path: Path) -> SegmentFile:
    """The fields of a TOML segment list (see ``Track.from_segment_file``), with located errors."""
    text = path.read_text(encoding="utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        match = re.search(r"line (\d+)", str(err))
        raise TrackFileError(f"TOML syntax error: {err}", "valid TOML (https://toml.io)",
                             file=path, line=int(match.group(1)) if match else None) from None
    fields = _TomlFields(path, text)
    for key in data:
        if key not in _TOML_TOP_KEYS:
            raise fields.error(key, "unknown field", f"one of {', '.join(_TOML_TOP_KEYS)}")
    name = data.get("name", path.stem)
    if not isinstance(name, str):
        raise fields.error("name", f"{name!r} is not a string", "a track name in quotes")
    half_width = _half_width(data, fields)
    close = data.get("close", True)
    if not isinstance(close, bool):
        raise fields.error("close", f"{close!r} is not a boolean", "close = true or close = false")
    close_tol = (fields.number(data, "close_tol", "a tolerance > 0 in metres")
                 if "close_tol" in data else 1e-3)
    if close_tol <= 0:
        raise fields.error("close_tol", f"{close_tol:g} is not positive", "a tolerance > 0 in metres")
    start = data.get("start", [0.0, 0.0])
    if (not isinstance(start, list) or len(start) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in start)):
        raise fields.error("start", f"{start!r} is not a point", "start = [x, y] in metres")
    heading = math.radians(fields.number(data, "heading_deg", "a heading in degrees")
                           if "heading_deg" in data else 0.0)
    tables = data.get("segment", [])
    if not isinstance(tables, list) or not tables:
        raise TrackFileError("no segments", "at least one [[segment]] table with a length "
                             "(and a radius for an arc)", file=path, field="segment")
    segments = tuple(_segment(table, i, fields) for i, table in enumerate(tables, start=1))
    return SegmentFile(name, segments, half_width, (start[0], start[1]), heading, close, close_tol,
                       close_line=fields.line_of("close"))


class _TomlFields:
    """Where the fields of a segment list are, for errors that name the line and the field."""

    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self.lines = text.splitlines()
        self.headers = [i + 1 for i, line in enumerate(self.lines)
                        if re.match(r"\s*\[\[\s*segment\s*\]\]", line)]

    def line_of(self, key: str, segment: int | None = None) -> int | None:
        """Line of `key = ...` at the top level or inside the given [[segment]] (1-based)."""
        lines, headers = self.lines, self.headers
        if segment is None:
            first, last = 0, headers[0] - 1 if headers else len(lines)
        else:
            if segment > len(headers):
                return None
            first = headers[segment - 1]
            last = headers[segment] - 1 if segment < len(headers) else len(lines)
        for i in range(first, last):
            if re.match(rf"\s*{re.escape(key)}\s*=", lines[i]):
                return i + 1
        return headers[segment - 1] if segment is not None else None

    def error(self, key: str, what: str, expected: str, segment: int | None = None) -> TrackFileError:
        name = key if segment is None else f"segment[{segment}].{key}"
        return TrackFileError(what, expected, file=self.path, line=self.line_of(key, segment),
                              field=name)

    def number(self, table: dict, key: str, expected: str, segment: int | None = None) -> float:
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.error(key, f"{value!r} is not a number", expected, segment)
        return float(value)


def _half_width(data: dict, fields: _TomlFields) -> tuple[float, float]:
    """(w_left, w_right) from ``half_width`` or from ``half_width_left`` and ``half_width_right``."""
    if "half_width" in data:
        if "half_width_left" in data or "half_width_right" in data:
            raise fields.error("half_width", "given together with half_width_left/right",
                               "either half_width or both half_width_left and half_width_right")
        keys = ["half_width"]
    else:
        keys = ["half_width_left", "half_width_right"]
    half: list[float] = []
    for key in keys:
        if key not in data:
            raise fields.error(key, "missing", "half_width = <metres> (or half_width_left and "
                               "half_width_right)")
        w = fields.number(data, key, "a half width > 0 in metres")
        if w <= 0:
            raise fields.error(key, f"half width {w:g} is not positive", "a half width > 0 in metres")
        half.append(w)
    return (half[0], half[0]) if len(half) == 1 else (half[0], half[1])


def _segment(table: dict, i: int, fields: _TomlFields) -> Segment:
    """The i-th [[segment]] table (from 1): a length, and a radius for an arc (or its angle_deg)."""
    for key in table:
        if key not in _TOML_SEGMENT_KEYS:
            raise fields.error(key, "unknown field", f"one of {', '.join(_TOML_SEGMENT_KEYS)}", i)
    radius = None
    if "radius" in table:
        radius = fields.number(table, "radius", "a signed radius in metres (+ turns left)", i)
        if radius == 0:
            raise fields.error("radius", "a zero radius", "a non-zero signed radius in metres "
                               "(+ turns left), or no radius for a straight", i)
    if "length" in table and "angle_deg" in table:
        raise fields.error("angle_deg", "given together with length", "either length or angle_deg", i)
    if "angle_deg" in table:
        if radius is None:
            raise fields.error("angle_deg", "an angle for a straight", "a radius with angle_deg, "
                               "or a length for a straight", i)
        angle = fields.number(table, "angle_deg", "an angle > 0 in degrees", i)
        if angle <= 0:
            raise fields.error("angle_deg", f"angle {angle:g} is not positive", "an angle > 0 in "
                               "degrees (the sign of radius gives the turn direction)", i)
        return Segment(abs(radius) * math.radians(angle), radius)
    if "length" not in table:
        raise fields.error("length", "missing", "length = <metres> (or angle_deg for an arc)", i)
    length = fields.number(table, "length", "a length > 0 in metres", i)
    if length <= 0:
        raise fields.error("length", f"length {length:g} is not positive", "a length > 0 in metres", i)
    return Segment(length, radius)
