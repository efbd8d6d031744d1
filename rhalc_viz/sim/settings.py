"""The live settings: the values a running simulation takes from commands (the app's controls).

One table, the fields of `Settings`, each with its `Setting`: its type, its range or choices, what
None means, and the app's label and hint. From it come the commands (`SETTINGS`), their clamps
(`Settings.changed`), the values a snapshot shows (`Snapshot.settings`), the replay's columns
(`sim/replay.py`), the app's controls with their handlers and sync (`viewer/_gui.py`), and the
controller's knobs (`Simulation.controller_config`: a setting named like a `ControllerConfig` field
is passed on to it). A setting that is not an override starts at the `SimConfig` field of its name,
so it also has a command-line flag and can be a sweep axis. docs/extending.md, "Add a live setting".
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, get_args

from ..car import CarParams
from ..control import Objective

OBJECTIVES: tuple[str, ...] = get_args(Objective)
"""The information terms the `objective` command takes."""


@dataclasses.dataclass(frozen=True)
class Setting:
    """How one live setting takes a command's value, and how the app shows it."""

    kind: type
    """float, int, bool or str (one of `choices`)."""
    label: str
    """The app's label."""
    hint: str
    """The app's hint: what the setting does."""
    range: tuple[float, float] | None = None
    """Numbers: a command's value is clamped into [low, high] (the app's slider spans it)."""
    step: float = 1.0
    """Numbers: the app's slider step."""
    choices: tuple[str, ...] = ()
    """Names: the values a command may take."""
    zero_is_none: bool = False
    """0 stands for None in the commands, the app and the replay (max_iterations: until converged)."""
    override: bool = False
    """None = the current phase's value (a `Phase` field of the same name); a run starts at None."""
    presets: tuple[float, ...] = ()
    """Values the app offers as a row of buttons under the number box (a wide range, fine near 0)."""

    def clamp(self, name: str, value: Any) -> Any:
        """A command's `value` made usable: a number clamped into `range` (an int rounded), a name
        checked against `choices`. Raises ValueError for a value that cannot be used."""
        if value is None and (self.override or self.zero_is_none):
            return None
        if self.kind is bool:
            return bool(value)
        if self.kind is str:
            if value not in self.choices:
                raise ValueError(f"unknown {name} {value!r}; expected one of {', '.join(self.choices)}")
            return value
        x = float(value)
        if math.isnan(x):
            raise ValueError(f"{name}: not a number")
        x = min(max(x, self.range[0]), self.range[1])
        if self.kind is float:
            return x
        k = int(round(x))
        return None if self.zero_is_none and k == 0 else k

    def shown(self, value: Any) -> Any:
        """The value as the app's control shows it: None as 0 (where 0 means None), a number inside
        the control's range (a run may start outside it: `--kappa 6`)."""
        if value is None:
            return 0 if self.zero_is_none else value
        if self.range is None:
            return value
        return self.kind(min(max(value, self.range[0]), self.range[1]))


def _setting(**spec) -> Any:
    return dataclasses.field(default=None, metadata={"setting": Setting(**spec)})


@dataclasses.dataclass(frozen=True)
class Settings:
    """The run's values the commands change: the controller's knobs and overrides of the phase's.
    A snapshot holds them resolved (`resolved`: no override left None)."""

    gamma: float | None = _setting(
        kind=float, range=(0.0, 100.0), override=True, presets=(0.0, 0.1, 1.0, 10.0, 100.0), label="gamma",
        hint="Information weight (0 = tracking only). Applies at the next step.")
    """Information weight of the controller (None = the phase's)."""
    learning: bool | None = _setting(kind=bool, override=True, label="learning",
                                     hint="Add each step's observation to the GP data.")
    """Collect data or not (None = the phase's choice)."""
    objective: str = _setting(kind=str, choices=OBJECTIVES, label="objective",
                              hint="Information term of the controller.")
    """Information term of the controller (`Objective`)."""
    kappa: float = _setting(
        kind=float, range=(0.0, 5.0), step=0.05, label="kappa",
        hint="Uncertainty-aware track margins: the borders move inwards by kappa times the predicted "
             "position std along the track normal (0 = the paper's formulation).")
    """Weight of the uncertainty-aware track margins."""
    v_ref: float = _setting(kind=float, range=(0.1, CarParams().v_max), step=0.05, label="v_ref (m/s)",
                            hint="Reference speed of the tracking cost.")
    """Reference speed (m/s)."""
    horizon: int = _setting(kind=int, range=(1, 30), label="horizon H",
                            hint="Control horizon: the steps the controller plans ahead.")
    """Control horizon H."""
    max_iterations: int | None = _setting(
        kind=int, range=(0, 20), zero_is_none=True, label="max SCP iterations",
        hint="Real-time mode: at most this many SCP iterations per step (0 = until converged).")
    """Real-time mode's SCP iteration cap (None = until converged)."""

    @classmethod
    def from_config(cls, config) -> "Settings":
        """The settings a run of `config` (a `SimConfig`) starts with: its values, no override."""
        return cls(**{name: getattr(config, name) for name, spec in SETTING.items() if not spec.override})

    def changed(self, name: str, value: Any) -> "Settings":
        """These settings with command `name` applied, its value clamped (`Setting.clamp`).
        Raises ValueError for a value that cannot be used (an unknown objective, not a number)."""
        if name not in SETTING:
            raise ValueError(f"{name!r} is not a setting; expected one of {', '.join(SETTINGS)}")
        return dataclasses.replace(self, **{name: SETTING[name].clamp(name, value)})

    def resolved(self, phase) -> "Settings":
        """These settings with every override left None taken from `phase` (a `Phase`)."""
        return dataclasses.replace(self, **{name: getattr(phase, name) for name, spec in SETTING.items()
                                            if spec.override and getattr(self, name) is None})


SETTING: dict[str, Setting] = {f.name: f.metadata["setting"] for f in dataclasses.fields(Settings)}
"""Each live setting's `Setting`, in the app's order."""
SETTINGS: tuple[str, ...] = tuple(SETTING)
"""Commands that change the `Settings` field of the same name."""
