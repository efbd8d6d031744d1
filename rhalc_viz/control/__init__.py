"""The controller: RHALC by sequential convex programming (`controller`), what it optimises and
returns (`config`), the information terms (`information`), the uncertainty-aware track margins
(`margins`), the convex subproblem and its QP backends (`dense_qp`, `qp`), the information term's
curvature in it (`curvature`), the compiled engine (`engine`, `_kernels`), and the pure-pursuit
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
from .controller import Controller, Rollout, Start, StepProblem, trust_update, warm_up
from .curvature import Curvature
from .engine import Engine
from .information import INFORMATION_TERMS, InformationTerm
from .margins import position_covariance

__all__ = [
    "DEFAULT_ALLOWANCE_SPEED",
    "DEFAULT_KAPPA",
    "MAX_TIGHTENING",
    "Backend",
    "Controller",
    "ControllerConfig",
    "Curvature",
    "Engine",
    "INFORMATION_TERMS",
    "InformationTerm",
    "Mode",
    "Objective",
    "Plan",
    "Rollout",
    "SCPParams",
    "Start",
    "StepProblem",
    "position_covariance",
    "trust_update",
    "warm_up",
]
