"""What `reproduce` runs: a `Study` preset of the sweep engine, one named cell per variant (a scenario
and the settings in which it differs from its defaults), and the names the tables are built from."""

from __future__ import annotations

from typing import get_args

from ...control import DEFAULT_KAPPA
from ...control.config import Objective
from ..sweep.grid import Cell, Study

MODEL_TYPES = {"OE": "oed", "RE": "random", "AL": "online-al", "non-AL": "online-noal"}
"""Paper Table I label -> scenario (objective logdet)."""
TABLE_I = {**MODEL_TYPES, **{f"{label} (paper inputs)": f"{sc}-paper-inputs" for label, sc in MODEL_TYPES.items()}}
"""Table I row -> variant name; the rows marked (paper inputs) take the paper's v_k instead of v_mid."""
FRESH_FIT_RESTARTS = 20
"""The Table I runs' datasets are refitted from scratch with this many fresh restarts, to compare the
in-loop models with the best optimum the data support (fresh_fit.json beside metrics.json)."""
ABLATION = {obj: {"logdet": "online-al", "none": "online-noal"}.get(obj, f"online-al-{obj}") for obj in get_args(Objective)}
"""Information objective compared on the online scenario -> its variant. With no information term gamma
weighs nothing: objective none *is* online-noal (the same configuration, bit for bit), so it is not rerun."""
TRACKS = ("upenn", "ucb")
"""The race tracks of every scenario, and the learning tracks of the kappa ablation: upenn (the online
scenario's) and the Berkeley L-shape."""


def variant(scenario: str, objective: str = "logdet", kappa: float = DEFAULT_KAPPA, track: str | None = None,
            gp_inputs: str = "mid-speed") -> Cell:
    """The cell of `scenario` with the settings that differ from its defaults; named by the scenario and
    each difference ("online-al-ucb-kappa0"), labelled by them ("online-al (on ucb, kappa 0)"). The
    Table I runs' datasets are also refitted from scratch (`FRESH_FIT_RESTARTS`)."""
    differences = [(short, long) for value, default, short, long in (
        (objective, "logdet", objective, f"objective {objective}"),
        (track, None, track, f"on {track}"),
        (float(kappa), DEFAULT_KAPPA, f"kappa{kappa:g}", f"kappa {kappa:g}"),
        (gp_inputs, "mid-speed", f"{gp_inputs}-inputs", f"{gp_inputs} GP inputs"),
    ) if value != default]
    settings = {"scenario": scenario, "objective": objective, "kappa": float(kappa), "track": track,
                "gp_inputs": gp_inputs}
    name = "-".join([scenario] + [short for short, _ in differences])
    label = scenario + (f" ({', '.join(long for _, long in differences)})" if differences else "")
    return Cell(settings, name, label, FRESH_FIT_RESTARTS if name in TABLE_I.values() else 0)


MAIN_VARIANTS = (
    # most expensive first, so that the pool does not end on one long run
    variant("online-al"),
    variant("online-al", "marginal"),
    variant("online-al", "variance"),
    variant("oed"),
    variant("online-noal"),
    variant("random"),
    *(variant(sc, gp_inputs="paper") for sc in MODEL_TYPES.values()),
)


def safety_variant(scenario: str, track: str, kappa: float) -> Cell:
    """The online run learning on `track` with `kappa` (upenn is the scenario's own track)."""
    return variant(scenario, kappa=float(kappa), track=None if track == "upenn" else track)


def kappa_list(kappas) -> list[float]:
    """The ablation's kappas: the given ones, 0 (the paper's formulation) and the default."""
    return sorted({float(k) for k in (*kappas, 0.0, DEFAULT_KAPPA)})


def reproduce_study(seeds: int, kappas=()) -> Study:
    """The main runs, then the kappa ablation's (AL and non-AL on each track, each kappa) x `seeds` seeds."""
    cells = list(MAIN_VARIANTS)
    for kappa in kappa_list(kappas):
        for track in TRACKS:
            for scenario in ("online-al", "online-noal"):
                if (cell := safety_variant(scenario, track, kappa)) not in cells:
                    cells.append(cell)
    return Study({}, seeds=seeds, preset=tuple(cells))
