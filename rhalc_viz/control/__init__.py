"""The controller: RHALC by sequential convex programming (`controller`), what it optimises and
returns (`config`), the uncertainty-aware track margins (`margins`), the convex subproblem and its
two QP backends (`qp`), the information term's curvature in it (`curvature`), and the pure-pursuit
pilot (`pilot`)."""

from .config import (
    DEFAULT_ALLOWANCE_SPEED,
    DEFAULT_KAPPA,
    MAX_TIGHTENING,
    Backend,
    ControllerConfig,
    Mode,
    Objective,
    Plan,
    SCPParams,
)
from .controller import Controller, trust_update
from .curvature import Curvature
from .margins import position_covariance

__all__ = [
    "DEFAULT_ALLOWANCE_SPEED",
    "DEFAULT_KAPPA",
    "MAX_TIGHTENING",
    "Backend",
    "Controller",
    "ControllerConfig",
    "Curvature",
    "Mode",
    "Objective",
    "Plan",
    "SCPParams",
    "position_covariance",
    "trust_update",
]
