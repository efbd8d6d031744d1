"""The learned models: GP regression with its entropy and gradients (`gp`), the three GPs of the
car's increments and their training data (`dynamics`), model quality on the paper's Table I grid
(`quality`) and calibration counts (`calibration`)."""

from .calibration import Coverage, VarianceScale
from .dynamics import FIT_RESTARTS, FIT_ROWS, GP_NAMES, Dataset, DynamicsModels, fit_bounds, random_dataset
from .gp import GP, GPBounds, GPNumericalError, GPParams, Linearization
from .quality import model_quality

__all__ = [
    "FIT_RESTARTS",
    "FIT_ROWS",
    "GP",
    "GP_NAMES",
    "Coverage",
    "Dataset",
    "DynamicsModels",
    "GPBounds",
    "GPNumericalError",
    "GPParams",
    "Linearization",
    "VarianceScale",
    "fit_bounds",
    "model_quality",
    "random_dataset",
]
