"""The text of the tables: numbers, intervals and table cells as `sweep.md`, `table.md` and the
bench's report write them, and the missing-runs section both experiment reports end with."""

from __future__ import annotations


def fmt(x, digits: int = 3) -> str:
    """A number with `digits` decimals, '—' for a missing one."""
    return "—" if x is None else f"{x:.{digits}f}"


def cell_text(s: dict | None, digits: int = 3) -> str:
    """A `t_interval` as a table cell: mean [lo, hi], or the mean alone with one seed, or '—'."""
    if s is None or s["mean"] is None:
        return "—"
    if s["lo"] is None:
        return fmt(s["mean"], digits)
    return f"{fmt(s['mean'], digits)} [{fmt(s['lo'], digits)}, {fmt(s['hi'], digits)}]"


def table_text(text) -> str:
    """Any text as one markdown table cell: '|' escaped, line breaks as spaces."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown_table(head: str, rows) -> list[str]:
    """A markdown table: `head` is the header's cells joined by ' | ', `rows` lists of cells."""
    return [f"| {head} |", "|" + "---|" * (head.count(" | ") + 1), *(f"| {' | '.join(map(str, r))} |" for r in rows)]


def missing_section(missing: list[dict], heading: str = "## Missing runs") -> list[str]:
    """The runs without metrics (`StudyRuns.missing`: cell, seed, reason) as markdown lines."""
    if not missing:
        return [f"{heading}\n", "None: every run finished.", ""]
    rows = markdown_table("run | seed | reason", ([table_text(m["cell"]), m["seed"], table_text(m["reason"])]
                                                   for m in missing))
    return [f"{heading}\n", *rows, "", "Means and intervals are over the runs that finished; rerun the same "
            "command to redo the missing ones.", ""]
