"""What a run writes down each step: the step records and the controller's timings, in append-only
logs whose views (`RecordTail`) are frozen and cost nothing to take, so every snapshot can carry one."""

from __future__ import annotations

import dataclasses
from typing import Generic, Iterator, TypeVar, overload

T = TypeVar("T")

RECORDS_KEPT_ENDLESS = 5000
"""Step records (and SCP timings) an endless run keeps: the app's plots and trail need far fewer."""


@dataclasses.dataclass(frozen=True)
class StepRecord:
    """One row of the trajectory and of the live plots."""

    step: int
    """Steps taken, this one included (1 for the first step of a run)."""
    time: float
    """Simulated time after the step (s)."""
    x: float
    """Position after the step (m)."""
    y: float
    """Position after the step (m)."""
    theta: float
    """Heading after the step (rad)."""
    v: float
    """Speed after the step (m/s)."""
    a: float
    """Acceleration applied over the step (m/s^2)."""
    alpha: float
    """Steering angle applied over the step (rad)."""
    s: float
    """Arc length along the track (m; 0 in the free area)."""
    lateral: float
    """Signed distance from the centre line, left positive (m; 0 in the free area)."""
    phase: str
    """Name of the phase the step belongs to."""
    track: str
    """Track name, or "free-area"."""
    crashed: bool
    """The car's centre left the track in this step (it is then put back on the centre line)."""
    scp_ms: float
    """Wall-clock time of the controller's plan (ms; NaN when the pilot or random inputs drove)."""
    iterations: int
    """SCP iterations of the plan (0 without one)."""
    status: str
    """The plan's status ("" without one)."""
    entropy: float
    """Sum of the plan's log det terms (NaN without a plan)."""
    n_data: int
    """Rows in the dataset after the step."""
    model_rmse: float
    """Mean RMSE of the three GPs on the Table I grid (NaN on steps that do not grade them)."""


@dataclasses.dataclass(frozen=True)
class Timing:
    """One controller plan's cost, for the SCP statistics of its phase."""

    ms: float
    """Wall-clock time of the plan (ms)."""
    iterations: int
    """SCP iterations."""
    fallback: bool
    """The controller fell back to the shifted previous plan (or to braking)."""


@dataclasses.dataclass(frozen=True, eq=False)
class RecordTail(Generic[T]):
    """A log up to one moment: indexed by absolute count like `RecordLog`, holding its newest items.

    It shares the log's list, which only ever grows beyond `stop` (a trim starts a new list), so the
    view never changes and taking one copies nothing.
    """

    items: list[T]
    """The log's list at the time (read only)."""
    first: int
    """Absolute index of items[0]: how many items the log had dropped."""
    stop: int
    """Absolute count of items up to this view."""
    keep: int | None = None
    """How many items the log keeps (for the error message)."""

    def __len__(self) -> int:
        return self.stop

    def __iter__(self) -> Iterator[T]:
        return iter(self.items[: self.stop - self.first])

    @overload
    def __getitem__(self, index: int) -> T: ...

    @overload
    def __getitem__(self, index: slice) -> list[T]: ...

    def __getitem__(self, index):
        if isinstance(index, slice):
            start, stop, stride = index.indices(self.stop)
            lo = self.first
            return self.items[max(start - lo, 0) : max(stop - lo, 0) : stride]
        absolute = index + self.stop if index < 0 else index
        if not 0 <= absolute < self.stop:
            raise IndexError(f"record {index} is beyond the {self.stop} records")
        if absolute < self.first:
            raise IndexError(f"record {index} was dropped (only the newest {self.keep} are kept)")
        return self.items[absolute - self.first]


class RecordLog(Generic[T]):
    """Append-only items, indexed by absolute count; keeps only the newest `keep` (None = all), so that
    an endless run in the app does not grow without bound."""

    def __init__(self, keep: int | None = None) -> None:
        self.keep = keep
        self._items: list[T] = []
        self._dropped = 0

    def append(self, item: T) -> None:
        self._items.append(item)
        if self.keep is not None and len(self._items) > 2 * self.keep:
            drop = len(self._items) - self.keep
            self._items = self._items[drop:]  # a new list: the views keep the old one as it was
            self._dropped += drop

    def tail(self) -> RecordTail[T]:
        """The items so far, as a frozen view (O(1))."""
        return RecordTail(self._items, self._dropped, self._dropped + len(self._items), self.keep)

    def __len__(self) -> int:
        return self._dropped + len(self._items)

    def __iter__(self) -> Iterator[T]:
        return iter(self.tail())

    def __getitem__(self, index):
        return self.tail()[index]
