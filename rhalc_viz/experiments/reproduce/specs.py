"""What `reproduce` runs: the variants (a scenario and the settings that differ from its defaults),
one `RunSpec` per variant and seed, and the names the tables are built from."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import get_args

from ...control import DEFAULT_KAPPA
from ...control.config import Objective
from ...sim.config import SimConfig
from ..sweep.engine import Task
from ..sweep.stats import GPS, METRICS  # noqa: F401  (re-exported: the tables' GPs and errors)

MODEL_TYPES = {"OE": "oed", "RE": "random", "AL": "online-al", "non-AL": "online-noal"}
"""Paper Table I label -> scenario (objective logdet)."""
PAPER_INPUTS = " (paper inputs)"
"""Suffix of the Table I rows whose GPs take the paper's inputs (v_k instead of v_mid)."""
TABLE_I = {**{label: sc for label, sc in MODEL_TYPES.items()},
           **{label + PAPER_INPUTS: f"{sc}-paper-inputs" for label, sc in MODEL_TYPES.items()}}
"""Table I row -> variant name."""
FRESH_FIT_RESTARTS = 20
"""The Table I runs' datasets are refitted from scratch with this many fresh restarts, to compare the
in-loop models with the best optimum the data support (fresh_fit.json beside metrics.json)."""
ABLATION: tuple[str, ...] = get_args(Objective)
"""Information objectives compared on the online scenario (logdet = online-al itself)."""
TRACKS = {"oed": ("upenn", "ucb"), "random": ("upenn", "ucb"), "online-al": ("upenn", "ucb"), "online-noal": ("upenn", "ucb")}
"""The race tracks of each scenario."""
SAFETY_TRACKS = ("upenn", "ucb")
"""Learning tracks of the kappa ablation: upenn (the online scenario's) and the Berkeley L-shape."""


@dataclasses.dataclass(frozen=True)
class Variant:
    """A scenario and the settings in which it differs from the scenario's defaults."""

    scenario: str
    objective: str = "logdet"
    """The information term (`ControllerConfig.objective`)."""
    kappa: float = DEFAULT_KAPPA
    """The track-margin factor (`ControllerConfig.kappa`)."""
    track: str | None = None
    """Learning track (None = the scenario's)."""
    gp_inputs: str = "mid-speed"
    """The GPs' speed input (`SimConfig.gp_inputs`)."""

    def _differences(self) -> list[tuple[str, str]]:
        """(folder-name part, description) of each setting that is not the scenario's default."""
        out = []
        if self.objective != "logdet":
            out.append((self.objective, f"objective {self.objective}"))
        if self.track is not None:
            out.append((self.track, f"on {self.track}"))
        if self.kappa != DEFAULT_KAPPA:
            out.append((f"kappa{self.kappa:g}", f"kappa {self.kappa:g}"))
        if self.gp_inputs != "mid-speed":
            out.append((f"{self.gp_inputs}-inputs", f"{self.gp_inputs} GP inputs"))
        return out

    @property
    def name(self) -> str:
        """The folder name: the scenario and each difference, joined by '-'."""
        return "-".join([self.scenario] + [short for short, _ in self._differences()])

    def describe(self) -> str:
        extra = [long for _, long in self._differences()]
        return self.scenario + (f" ({', '.join(extra)})" if extra else "")


MAIN_VARIANTS = (
    # most expensive first, so that the pool does not end on one long run
    Variant("online-al"),
    Variant("online-al", "marginal"),
    Variant("online-al", "variance"),
    Variant("oed"),
    Variant("online-noal"),
    Variant("random"),
    *(Variant(sc, gp_inputs="paper") for sc in MODEL_TYPES.values()),
)


def safety_variant(scenario: str, track: str, kappa: float) -> Variant:
    """The online run learning on `track` with `kappa` (upenn is the scenario's own track)."""
    return Variant(scenario, kappa=float(kappa), track=None if track == "upenn" else track)


def kappa_list(kappas) -> list[float]:
    """The ablation's kappas: the given ones, 0 (the paper's formulation) and the default."""
    return sorted({float(k) for k in (*kappas, 0.0, DEFAULT_KAPPA)})


def variants(kappas=()) -> tuple[Variant, ...]:
    """The main runs, then the kappa ablation's (AL and non-AL on each safety track, each kappa)."""
    out = list(MAIN_VARIANTS)
    for kappa in kappa_list(kappas):
        for track in SAFETY_TRACKS:
            for scenario in ("online-al", "online-noal"):
                v = safety_variant(scenario, track, kappa)
                if v not in out:
                    out.append(v)
    return tuple(out)


VARIANTS = variants()
"""The runs of `reproduce` with the default kappas."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run: a variant and a seed (a `Task` of the sweep engine)."""

    variant: Variant
    seed: int

    def config(self) -> SimConfig:
        v = self.variant
        return SimConfig(scenario=v.scenario, seed=self.seed, objective=v.objective, kappa=v.kappa, track=v.track,
                         gp_inputs=v.gp_inputs)

    def path(self, out: Path) -> Path:
        """The run's folder: out/runs/<variant name>/seed<s>."""
        return self.task().path(out)

    def task(self) -> Task:
        return Task(self.config(), f"runs/{self.variant.name}/seed{self.seed}", self.describe(), self.fresh_restarts)

    def describe(self) -> str:
        return f"{self.variant.describe()} seed {self.seed}"

    @property
    def fresh_restarts(self) -> int:
        """Fresh restarts of the refit from scratch after the run (Table I runs only, else 0)."""
        return FRESH_FIT_RESTARTS if self.variant.name in TABLE_I.values() else 0
